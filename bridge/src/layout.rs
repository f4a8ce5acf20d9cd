//! A machine-readable description of the wire layout, generated from the Rust definitions.
//!
//! `amf-selector wire-layout --json` prints [`wire_layout`]; the Python client's test compares
//! its ctypes mirror against it field by field (name, offset, type, count), so the two languages
//! cannot drift apart silently.

use core::mem::{align_of, offset_of, size_of};
use serde::Serialize;
use std::collections::BTreeMap;

use crate::outcome::{ComputeDevice, ComputeMode, CrossPrecision, DeviceFallback};
use crate::service::ServiceNames;
use crate::view::{Kernel, Objective, ProductPrecision};
use crate::wire::*;

/// One field of a `#[repr(C)]` struct.
#[derive(Debug, Clone, Serialize)]
pub struct FieldLayout {
    /// Field name, as in the Rust struct.
    pub name: &'static str,
    /// Byte offset from the start of the struct.
    pub offset: usize,
    /// Element type: `u8`, `u32`, `u64`, `f64` or the name of another struct.
    pub r#type: &'static str,
    /// Array length (1 for a scalar).
    pub count: usize,
}

/// One `#[repr(C)]` struct.
#[derive(Debug, Clone, Serialize)]
pub struct StructLayout {
    /// The iceoryx2 type name, which the Python mirror's `type_name()` must return.
    pub type_name: &'static str,
    /// `size_of` the struct, bytes.
    pub size: usize,
    /// `align_of` the struct, bytes.
    pub align: usize,
    /// Every field, in declaration order.
    pub fields: Vec<FieldLayout>,
}

/// Everything a client in another language needs to speak the protocol.
#[derive(Debug, Clone, Serialize)]
pub struct WireLayout {
    /// [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// [`REQUEST_MAGIC`].
    pub request_magic: u32,
    /// [`RESPONSE_MAGIC`].
    pub response_magic: u32,
    /// [`MAX_SECTIONS`].
    pub max_sections: usize,
    /// [`MAX_NDIM`].
    pub max_ndim: usize,
    /// [`SECTION_ALIGN`].
    pub section_align: u64,
    /// [`MESSAGE_CAPACITY`].
    pub message_capacity: usize,
    /// Payload element type of both directions (`u64` words).
    pub payload_element: &'static str,
    /// The `#[repr(C)]` structs by Rust name.
    pub structs: BTreeMap<&'static str, StructLayout>,
    /// [`DType`] codes by name.
    pub dtypes: BTreeMap<&'static str, u32>,
    /// [`FieldId`] codes by name.
    pub fields: BTreeMap<&'static str, u32>,
    /// [`ErrorCode`] codes by name.
    pub error_codes: BTreeMap<&'static str, u32>,
    /// Objective codes by name (header field `objective`).
    pub objectives: BTreeMap<&'static str, u32>,
    /// [`RequestKind`] codes by name (header field `kind`).
    pub kinds: BTreeMap<&'static str, u32>,
    /// Compute-mode codes by name (response header field `mode`).
    pub modes: BTreeMap<&'static str, u32>,
    /// Codes of the `compute_device` response scalar by name.
    pub compute_devices: BTreeMap<&'static str, u32>,
    /// Codes of the `cross_precision` response scalar by name.
    pub cross_precisions: BTreeMap<&'static str, u32>,
    /// Codes of the `device_fallback` response scalar by name.
    pub device_fallbacks: BTreeMap<&'static str, u32>,
    /// GP kernel profiles (header field `kernel`).
    pub kernels: BTreeMap<&'static str, u32>,
    /// Cross-product precisions (header field `precision`; 0: the selector chooses).
    pub precisions: BTreeMap<&'static str, u32>,
    /// Service names with `{instance}` where the instance name goes.
    pub services: ServiceNames,
}

macro_rules! field {
    ($ty:ty, $name:ident, $elem:literal, $count:expr) => {
        FieldLayout {
            name: stringify!($name),
            offset: offset_of!($ty, $name),
            r#type: $elem,
            count: $count,
        }
    };
}

fn section_entry() -> StructLayout {
    StructLayout {
        type_name: "amf::SectionEntry",
        size: size_of::<SectionEntry>(),
        align: align_of::<SectionEntry>(),
        fields: vec![
            field!(SectionEntry, field, "u32", 1),
            field!(SectionEntry, dtype, "u32", 1),
            field!(SectionEntry, ndim, "u32", 1),
            field!(SectionEntry, reserved, "u32", 1),
            field!(SectionEntry, shape, "u64", MAX_NDIM),
            field!(SectionEntry, offset, "u64", 1),
            field!(SectionEntry, nbytes, "u64", 1),
        ],
    }
}

fn request_header() -> StructLayout {
    StructLayout {
        type_name: "amf::RequestHeader",
        size: size_of::<RequestHeader>(),
        align: align_of::<RequestHeader>(),
        fields: vec![
            field!(RequestHeader, magic, "u32", 1),
            field!(RequestHeader, protocol_version, "u32", 1),
            field!(RequestHeader, request_id, "u64", 1),
            field!(RequestHeader, kind, "u32", 1),
            field!(RequestHeader, objective, "u32", 1),
            field!(RequestHeader, noise_var, "f64", 1),
            field!(RequestHeader, prior_var, "f64", 1),
            field!(RequestHeader, seed, "u64", 1),
            field!(RequestHeader, temperature, "f64", 1),
            field!(RequestHeader, batch_size, "u32", 1),
            field!(RequestHeader, n_tasks, "u32", 1),
            field!(RequestHeader, normalize, "u32", 1),
            field!(RequestHeader, max_proxies, "u32", 1),
            field!(RequestHeader, n_sections, "u32", 1),
            field!(RequestHeader, kernel, "u32", 1),
            field!(RequestHeader, state_lengthscale, "f64", 1),
            field!(RequestHeader, task_lengthscale, "f64", 1),
            field!(RequestHeader, payload_bytes, "u64", 1),
            field!(RequestHeader, session_id, "u64", 1),
            field!(RequestHeader, kappa, "f64", 1),
            field!(RequestHeader, ranking_id, "u64", 1),
            field!(RequestHeader, precision, "u32", 1),
            field!(RequestHeader, reserved, "u32", 1),
            field!(RequestHeader, sections, "SectionEntry", MAX_SECTIONS),
        ],
    }
}

fn response_header() -> StructLayout {
    StructLayout {
        type_name: "amf::ResponseHeader",
        size: size_of::<ResponseHeader>(),
        align: align_of::<ResponseHeader>(),
        fields: vec![
            field!(ResponseHeader, magic, "u32", 1),
            field!(ResponseHeader, protocol_version, "u32", 1),
            field!(ResponseHeader, request_id, "u64", 1),
            field!(ResponseHeader, status, "u32", 1),
            field!(ResponseHeader, error_field, "u32", 1),
            field!(ResponseHeader, mode, "u32", 1),
            field!(ResponseHeader, n_sections, "u32", 1),
            field!(ResponseHeader, decode_seconds, "f64", 1),
            field!(ResponseHeader, compute_seconds, "f64", 1),
            field!(ResponseHeader, encode_seconds, "f64", 1),
            field!(ResponseHeader, payload_bytes, "u64", 1),
            field!(ResponseHeader, session_id, "u64", 1),
            field!(ResponseHeader, ranking_id, "u64", 1),
            field!(ResponseHeader, message, "u8", MESSAGE_CAPACITY),
            field!(ResponseHeader, sections, "SectionEntry", MAX_SECTIONS),
        ],
    }
}

/// The layout of this build of the protocol.
pub fn wire_layout() -> WireLayout {
    WireLayout {
        protocol_version: PROTOCOL_VERSION,
        request_magic: REQUEST_MAGIC,
        response_magic: RESPONSE_MAGIC,
        max_sections: MAX_SECTIONS,
        max_ndim: MAX_NDIM,
        section_align: SECTION_ALIGN,
        message_capacity: MESSAGE_CAPACITY,
        payload_element: "u64",
        structs: BTreeMap::from([
            ("SectionEntry", section_entry()),
            ("RequestHeader", request_header()),
            ("ResponseHeader", response_header()),
        ]),
        dtypes: DType::ALL.iter().map(|d| (d.name(), d.code())).collect(),
        fields: FieldId::ALL.iter().map(|f| (f.name(), f.code())).collect(),
        error_codes: ErrorCode::ALL
            .iter()
            .map(|e| (e.name(), e.code()))
            .collect(),
        objectives: Objective::ALL
            .iter()
            .map(|o| (o.name(), o.code()))
            .collect(),
        kinds: RequestKind::ALL
            .iter()
            .map(|k| (k.name(), k.code()))
            .collect(),
        modes: ComputeMode::ALL
            .iter()
            .map(|m| (m.name(), m.code()))
            .collect(),
        compute_devices: ComputeDevice::ALL
            .iter()
            .map(|d| (d.name(), d.code()))
            .collect(),
        cross_precisions: CrossPrecision::ALL
            .iter()
            .map(|p| (p.name(), p.code()))
            .collect(),
        device_fallbacks: DeviceFallback::ALL
            .iter()
            .map(|f| (f.name(), f.code()))
            .collect(),
        kernels: Kernel::ALL.iter().map(|k| (k.name(), k.code())).collect(),
        precisions: ProductPrecision::ALL
            .iter()
            .map(|p| (p.name(), p.code()))
            .collect(),
        services: ServiceNames::template(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_tile_each_struct_without_gaps() {
        let layout = wire_layout();
        for (name, s) in &layout.structs {
            let mut end = 0;
            for f in &s.fields {
                assert_eq!(f.offset, end, "{name}.{} leaves a gap or overlaps", f.name);
                let elem = match f.r#type {
                    "u8" => 1,
                    "u32" => 4,
                    "u64" | "f64" => 8,
                    "SectionEntry" => size_of::<SectionEntry>(),
                    other => panic!("unknown element type {other}"),
                };
                end += elem * f.count;
            }
            assert_eq!(end, s.size, "{name} has trailing padding");
        }
    }

    #[test]
    fn codes_are_unique() {
        let layout = wire_layout();
        let mut codes: Vec<u32> = layout.fields.values().copied().collect();
        codes.sort();
        codes.dedup();
        assert_eq!(codes.len(), layout.fields.len());
        let mut codes: Vec<u32> = layout.error_codes.values().copied().collect();
        codes.sort();
        codes.dedup();
        assert_eq!(codes.len(), layout.error_codes.len());
    }
}
