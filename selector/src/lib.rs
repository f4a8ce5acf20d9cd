//! # amf-selector
//!
//! The engine of Active Multi-task Fine-tuning (kernels, posterior, objectives, greedy batches)
//! as a library, and the `amf-selector` binary around it: the long-lived iceoryx2 service and
//! an offline mode on `.npz` files. The engine never sees iceoryx2; the wire contract and its
//! validation live in the `amf-bridge` crate.

pub mod config;
pub mod engine;
pub mod fault_injection;
pub mod gp;
pub mod handler;
pub mod npz;
pub mod offline;
pub mod pool;
pub mod registry;
pub mod serve;
pub mod session;
pub mod shard;
pub mod spin;
