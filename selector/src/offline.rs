//! The offline mode: a request from an `.npz` file, the answer as JSON.
//!
//! The file is encoded into exactly the bytes a client would send and goes through the same
//! validation and engine as the service, so both modes answer alike.
//!
//! Keys are the wire field names of the request kind, plus scalar parameters as 0-d arrays:
//! `kind` (a string: `rank`, the default, `pool` or `gp`), `objective` (a string), `noise_var`,
//! `prior_var`, `normalize`, `batch_size`, `seed`, `n_tasks`, and for pool and GP requests
//! `temperature` and `max_proxies`, for GP requests `kernel` (a string: `rbf` or `matern52`),
//! `state_lengthscale` and `task_lengthscale`. An array present with zero rows is sent as such
//! (for pool and GP requests, an explicitly empty conditioning set).

use std::collections::BTreeMap;
use std::path::Path;

use amf_bridge::error::WireError;
use amf_bridge::outcome::Answer;
use amf_bridge::request::RequestParams;
use amf_bridge::sections::SectionWriter;
use amf_bridge::view::{Kernel, Objective};
use amf_bridge::wire::{DType, ErrorCode, FieldId, RequestHeader, RequestKind};

use crate::handler::{answer_request_guarded, HandlerConfig};
use crate::npz::{read_npz, NpyArray, NpyData, NpzError};

/// Why the offline mode failed.
#[derive(Debug, thiserror::Error)]
pub enum OfflineError {
    #[error(transparent)]
    Npz(#[from] NpzError),
    #[error("{0}")]
    Request(#[from] WireError),
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
}

/// Array fields of every kind in the canonical section order, with their wire dtype.
const ARRAY_FIELDS: [(FieldId, DType); 18] = [
    (FieldId::Conditioning, DType::F32),
    (FieldId::Targets, DType::F32),
    (FieldId::TargetWeights, DType::F32),
    (FieldId::TargetTasks, DType::U32),
    (FieldId::Candidates, DType::F32),
    (FieldId::CandidateBlock, DType::U32),
    (FieldId::BlockTask, DType::U32),
    (FieldId::BlockWeight, DType::F32),
    (FieldId::TaskCounts, DType::U32),
    (FieldId::PoolEmbeddings, DType::F32),
    (FieldId::PoolTraj, DType::U32),
    (FieldId::TrajTask, DType::U32),
    (FieldId::TrajLoglik, DType::F32),
    (FieldId::TaskWeights, DType::F32),
    (FieldId::PoolStates, DType::F32),
    (FieldId::TaskFeatures, DType::F32),
    (FieldId::ConditioningStates, DType::F32),
    (FieldId::ConditioningTasks, DType::U32),
];

const PARAM_FIELDS: [FieldId; 13] = [
    FieldId::Kind,
    FieldId::ObjectiveParam,
    FieldId::NoiseVar,
    FieldId::PriorVar,
    FieldId::Normalize,
    FieldId::BatchSize,
    FieldId::Seed,
    FieldId::NTasks,
    FieldId::Temperature,
    FieldId::MaxProxies,
    FieldId::KernelParam,
    FieldId::StateLengthscale,
    FieldId::TaskLengthscale,
];

fn bad(code: ErrorCode, field: FieldId, message: String) -> WireError {
    WireError::new(code, field, message)
}

fn scalar(
    arrays: &BTreeMap<String, NpyArray>,
    field: FieldId,
) -> Result<Option<&NpyData>, WireError> {
    let Some(a) = arrays.get(field.name()) else {
        return Ok(None);
    };
    if a.shape.iter().product::<usize>() != 1 {
        return Err(bad(
            ErrorCode::BadShape,
            field,
            format!(
                "{} must be a scalar (0-d array), got shape {:?}",
                field.name(),
                a.shape
            ),
        ));
    }
    Ok(Some(&a.data))
}

fn scalar_f64(
    arrays: &BTreeMap<String, NpyArray>,
    field: FieldId,
) -> Result<Option<f64>, WireError> {
    Ok(match scalar(arrays, field)? {
        None => None,
        Some(NpyData::Float(v)) => Some(v[0]),
        Some(NpyData::Int(v)) => Some(v[0] as f64),
        Some(other) => {
            return Err(bad(
                ErrorCode::BadDtype,
                field,
                format!("{} must be a number, got {}", field.name(), other.kind()),
            ))
        }
    })
}

fn scalar_int(
    arrays: &BTreeMap<String, NpyArray>,
    field: FieldId,
    max: u64,
) -> Result<Option<u64>, WireError> {
    Ok(match scalar(arrays, field)? {
        None => None,
        Some(NpyData::Int(v)) if (0..=max as i128).contains(&v[0]) => Some(v[0] as u64),
        Some(NpyData::Int(v)) => {
            return Err(bad(
                ErrorCode::BadParameter,
                field,
                format!("{} = {} is outside 0..={max}", field.name(), v[0]),
            ))
        }
        Some(other) => {
            return Err(bad(
                ErrorCode::BadDtype,
                field,
                format!("{} must be an integer, got {}", field.name(), other.kind()),
            ))
        }
    })
}

fn scalar_str(
    arrays: &BTreeMap<String, NpyArray>,
    field: FieldId,
) -> Result<Option<&str>, WireError> {
    match scalar(arrays, field)? {
        None => Ok(None),
        Some(NpyData::Str(s)) => Ok(Some(&s[0])),
        Some(other) => Err(bad(
            ErrorCode::BadDtype,
            field,
            format!("{} must be a string, got {}", field.name(), other.kind()),
        )),
    }
}

/// The request kind named by the `kind` key (default `rank`).
fn kind(arrays: &BTreeMap<String, NpyArray>) -> Result<RequestKind, WireError> {
    let Some(name) = scalar_str(arrays, FieldId::Kind)? else {
        return Ok(RequestKind::Rank);
    };
    RequestKind::from_name(name)
        .filter(|k| *k != RequestKind::Ping)
        .ok_or_else(|| {
            bad(
                ErrorCode::Unsupported,
                FieldId::Kind,
                format!("kind {name:?} is unknown; use one of \"rank\", \"pool\", \"gp\""),
            )
        })
}

/// Writes the pool and GP parameters of the file into `header`.
fn kind_params(
    arrays: &BTreeMap<String, NpyArray>,
    header: &mut RequestHeader,
) -> Result<(), WireError> {
    if let Some(t) = scalar_f64(arrays, FieldId::Temperature)? {
        header.temperature = t;
    }
    if let Some(m) = scalar_int(arrays, FieldId::MaxProxies, u32::MAX as u64)? {
        header.max_proxies = m as u32;
    }
    if let Some(name) = scalar_str(arrays, FieldId::KernelParam)? {
        let kernel = Kernel::from_name(name).ok_or_else(|| {
            let names: Vec<_> = Kernel::ALL.iter().map(|k| k.name()).collect();
            bad(
                ErrorCode::BadParameter,
                FieldId::KernelParam,
                format!("kernel {name:?} is unknown; use one of {names:?}"),
            )
        })?;
        header.kernel = kernel.code();
    }
    if let Some(l) = scalar_f64(arrays, FieldId::StateLengthscale)? {
        header.state_lengthscale = l;
    }
    if let Some(l) = scalar_f64(arrays, FieldId::TaskLengthscale)? {
        header.task_lengthscale = l;
    }
    Ok(())
}

fn params(arrays: &BTreeMap<String, NpyArray>) -> Result<RequestParams, WireError> {
    let mut p = RequestParams::default();
    if let Some(o) = scalar(arrays, FieldId::ObjectiveParam)? {
        let NpyData::Str(s) = o else {
            return Err(bad(
                ErrorCode::BadDtype,
                FieldId::ObjectiveParam,
                "objective must be a string".into(),
            ));
        };
        p.objective = Objective::from_name(&s[0]).ok_or_else(|| {
            let names: Vec<_> = Objective::ALL.iter().map(|o| o.name()).collect();
            bad(
                ErrorCode::BadParameter,
                FieldId::ObjectiveParam,
                format!("objective {:?} is unknown; use one of {names:?}", s[0]),
            )
        })?;
    }
    p.noise_var = scalar_f64(arrays, FieldId::NoiseVar)?;
    p.prior_var = scalar_f64(arrays, FieldId::PriorVar)?;
    if let Some(n) = scalar(arrays, FieldId::Normalize)? {
        p.normalize = match n {
            NpyData::Bool(v) => v[0],
            NpyData::Int(v) if v[0] == 0 || v[0] == 1 => v[0] == 1,
            _ => {
                return Err(bad(
                    ErrorCode::BadParameter,
                    FieldId::Normalize,
                    "normalize must be a bool".into(),
                ))
            }
        };
    }
    if let Some(b) = scalar_int(arrays, FieldId::BatchSize, u32::MAX as u64)? {
        p.batch_size = b as u32;
    }
    if let Some(s) = scalar_int(arrays, FieldId::Seed, u64::MAX)? {
        p.seed = s;
    }
    p.n_tasks = scalar_int(arrays, FieldId::NTasks, u32::MAX as u64)?.map(|n| n as u32);
    Ok(p)
}

/// Converts one array to its wire dtype as little-endian bytes.
fn wire_bytes(field: FieldId, dtype: DType, a: &NpyArray) -> Result<Vec<u8>, WireError> {
    let name = field.name();
    match (dtype, &a.data) {
        (DType::F32, NpyData::Float(v)) => {
            Ok(v.iter().flat_map(|&x| (x as f32).to_le_bytes()).collect())
        }
        (DType::F32, NpyData::Int(v)) => {
            Ok(v.iter().flat_map(|&x| (x as f32).to_le_bytes()).collect())
        }
        (DType::U32, NpyData::Int(v)) => {
            if let Some(i) = v.iter().position(|&x| !(0..=u32::MAX as i128).contains(&x)) {
                return Err(bad(
                    ErrorCode::OutOfRange,
                    field,
                    format!("{name}[{i}] = {} does not fit an unsigned 32-bit id", v[i]),
                ));
            }
            Ok(v.iter().flat_map(|&x| (x as u32).to_le_bytes()).collect())
        }
        (_, data) => Err(bad(
            ErrorCode::BadDtype,
            field,
            format!(
                "{name} must be {} (numbers), got {} ({})",
                dtype.name(),
                data.kind(),
                a.descr
            ),
        )),
    }
}

/// Answers the request stored in `input` (any kind).
pub fn rank_file(input: &Path, config: &HandlerConfig) -> Result<Answer, OfflineError> {
    let arrays = read_npz(input, config.limits.max_request_bytes)?;
    let known = |k: &str| {
        ARRAY_FIELDS.iter().any(|(f, _)| f.name() == k)
            || PARAM_FIELDS.iter().any(|f| f.name() == k)
    };
    if let Some(unknown) = arrays.keys().find(|k| !known(k)) {
        let mut names: Vec<&str> = ARRAY_FIELDS.iter().map(|(f, _)| f.name()).collect();
        names.extend(PARAM_FIELDS.iter().map(|f| f.name()));
        return Err(bad(
            ErrorCode::BadSection,
            FieldId::Payload,
            format!(
                "unknown key {unknown:?} in {}; known keys: {names:?}",
                input.display()
            ),
        )
        .into());
    }
    let kind = kind(&arrays)?;
    let params = params(&arrays)?;
    let mut writer = SectionWriter::new();
    let mut ids: Vec<u32> = Vec::new();
    let mut n_task_counts = None;
    let mut n_pool_tasks = None;
    for (field, dtype) in ARRAY_FIELDS {
        let Some(a) = arrays.get(field.name()) else {
            continue;
        };
        if a.shape.len() > amf_bridge::wire::MAX_NDIM {
            return Err(bad(
                ErrorCode::BadShape,
                field,
                format!(
                    "{} has {} dimensions; at most 3",
                    field.name(),
                    a.shape.len()
                ),
            )
            .into());
        }
        let bytes = wire_bytes(field, dtype, a)?;
        if matches!(field, FieldId::BlockTask | FieldId::TargetTasks) {
            ids.extend(
                bytes
                    .chunks_exact(4)
                    .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
        }
        if field == FieldId::TaskCounts {
            n_task_counts = Some(a.shape.iter().product::<usize>() as u32);
        }
        // Pool and GP requests: T is the first dimension of the pool embeddings / features.
        if matches!(
            (kind, field),
            (RequestKind::Pool, FieldId::PoolEmbeddings) | (RequestKind::Gp, FieldId::TaskFeatures)
        ) {
            n_pool_tasks = a.shape.first().map(|&t| t as u32);
        }
        writer.push_bytes(field, dtype, &a.shape, &bytes);
    }
    let n_tasks = params
        .n_tasks
        .or(n_pool_tasks)
        .or(n_task_counts)
        .unwrap_or_else(|| ids.iter().max().map_or(0, |m| m + 1));
    let mut header = params.header(1, n_tasks);
    header.kind = kind.code();
    kind_params(&arrays, &mut header)?;
    header.payload_bytes = writer.payload_bytes();
    let (payload, sections, n_sections) = writer.finish();
    header.sections = sections;
    header.n_sections = n_sections;
    Ok(answer_request_guarded(
        &header,
        bytemuck::cast_slice(&payload),
        config,
    )?)
}

/// Writes `outcome` as pretty JSON to `output`.
pub fn write_json(outcome: &Answer, output: &Path) -> Result<(), OfflineError> {
    let text = serde_json::to_string_pretty(outcome).expect("outcomes always serialise");
    std::fs::write(output, text + "\n").map_err(|source| OfflineError::Write {
        path: output.display().to_string(),
        source,
    })
}
