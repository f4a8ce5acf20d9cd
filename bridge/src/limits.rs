//! Limits the selector enforces on every request, and defaults of the math parameters.

use serde::{Deserialize, Serialize};

/// Upper bounds on a request; exceeding one is a `limit_exceeded` error naming the limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest request payload in bytes.
    pub max_request_bytes: u64,
    /// Largest number of rows of any one matrix (targets, candidates, conditioning).
    pub max_rows: u64,
    /// Largest embedding dimension d.
    pub max_dim: u64,
    /// Largest number of tasks T.
    pub max_tasks: u32,
    /// Largest number of candidate blocks K.
    pub max_blocks: u64,
    /// Largest batch size B.
    pub max_batch: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_request_bytes: 1 << 30,
            max_rows: 1 << 22,
            max_dim: 1 << 14,
            max_tasks: 1 << 16,
            max_blocks: 1 << 20,
            max_batch: 1024,
        }
    }
}

/// Values used when a request leaves a parameter at 0 ("selector default").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParamDefaults {
    /// Demonstration noise ρ².
    pub noise_var: f64,
    /// Prior variance σ_p².
    pub prior_var: f64,
}

impl Default for ParamDefaults {
    fn default() -> Self {
        Self {
            noise_var: 0.1,
            prior_var: 1.0,
        }
    }
}

/// Bounds on the stateful sessions of one selector (config table `[sessions]`).
///
/// A session holds its posterior between requests: in weight space a d×d f64 factor
/// (8·d² bytes), in function space the scaled rows and their kernel factor (8·(n·d + n²)
/// bytes). Every byte counts against `max_bytes`, checked before each open and append.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SessionLimits {
    /// Sessions open at once, over all clients (0 disables sessions).
    pub max_sessions: u32,
    /// Conditioning rows one session may hold (opened plus appended).
    pub max_rows: u64,
    /// Bytes all sessions' posteriors may hold together.
    pub max_bytes: u64,
    /// A session unused for this many seconds is dropped.
    pub idle_expiry_s: f64,
}

impl Default for SessionLimits {
    fn default() -> Self {
        Self {
            max_sessions: 64,
            max_rows: 1 << 20,
            max_bytes: 4 << 30,
            idle_expiry_s: 3600.0,
        }
    }
}

/// Bounds on the sharded rankings one selector holds between their steps (config table
/// `[sharded]`).
///
/// A shard of a sharded ranking keeps the shared memory of the request that opened it (one of
/// its client's `service.qos.max_active_requests_per_client` slots) and, between steps, its
/// posterior, its target variances and, for pool rankings, the gathered candidate and
/// conditioning rows. Those bytes count against `max_bytes`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShardLimits {
    /// Sharded rankings open at once, over all clients (0 disables sharded rankings).
    pub max_rankings: u32,
    /// Sharded rankings one client may have open at once (below
    /// `service.qos.max_active_requests_per_client`, whose slots their requests hold).
    pub max_per_client: u32,
    /// Bytes all open sharded rankings may hold between their steps.
    pub max_bytes: u64,
    /// A sharded ranking without a step for this many seconds is dropped.
    pub idle_expiry_s: f64,
}

impl Default for ShardLimits {
    fn default() -> Self {
        Self {
            max_rankings: 16,
            max_per_client: 2,
            max_bytes: 4 << 30,
            idle_expiry_s: 600.0,
        }
    }
}
