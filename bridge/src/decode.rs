//! Validation of a request: header, section table, shapes, parameters and values, in that order,
//! before any math. The result borrows the payload: no copy.

use crate::error::{fail, WireError};
use crate::limits::{Limits, ParamDefaults};
use crate::sections::{Section, SectionTable};
use crate::view::{MatrixView, Objective, RankParams, RankRequestView};
use crate::wire::{
    ErrorCode, FieldId, RequestHeader, RequestKind, PROTOCOL_VERSION, REQUEST_MAGIC,
};

/// Fields a request may carry.
pub fn is_request_field(field: FieldId) -> bool {
    (1..32).contains(&field.code())
}

/// Checks a `ping`: the envelope and the section table, not the values.
pub fn decode_ping(
    header: &RequestHeader,
    payload: &[u8],
    limits: &Limits,
) -> Result<(), WireError> {
    check_envelope(header, limits)?;
    SectionTable::parse(
        &header.sections,
        header.n_sections,
        payload,
        header.payload_bytes,
        is_request_field,
    )?;
    Ok(())
}

/// The kind of a request whose envelope is valid.
pub fn request_kind(header: &RequestHeader) -> Option<RequestKind> {
    RequestKind::from_code(header.kind)
}

/// Checks `header` and `payload` completely and returns typed views into `payload`.
pub fn decode_request<'a>(
    header: &'a RequestHeader,
    payload: &'a [u8],
    limits: &Limits,
    defaults: &ParamDefaults,
) -> Result<RankRequestView<'a>, WireError> {
    check_envelope(header, limits)?;
    if request_kind(header) != Some(RequestKind::Rank) {
        return fail(
            ErrorCode::Unsupported,
            FieldId::Kind,
            "this is not a rank request",
        );
    }
    let table = SectionTable::parse(
        &header.sections,
        header.n_sections,
        payload,
        header.payload_bytes,
        is_request_field,
    )?;
    let params = check_params(header, limits, defaults)?;

    let targets = matrix(table.require(FieldId::Targets)?, None, limits)?;
    let dim = targets.cols;
    if targets.rows == 0 {
        return fail(
            ErrorCode::BadShape,
            FieldId::Targets,
            "targets must have at least one row",
        );
    }
    let n_targets = targets.rows;
    let conditioning = match table.get(FieldId::Conditioning) {
        Some(s) => matrix(s, Some(dim), limits)?,
        None => MatrixView::empty(dim),
    };
    let candidates = matrix(table.require(FieldId::Candidates)?, Some(dim), limits)?;
    if candidates.rows == 0 {
        return fail(
            ErrorCode::BadShape,
            FieldId::Candidates,
            "candidates must have at least one row: nothing to rank",
        );
    }
    let candidate_block = vector_u32(
        table.require(FieldId::CandidateBlock)?,
        candidates.rows,
        "one entry per candidate row",
    )?;
    let block_task_section = table.require(FieldId::BlockTask)?;
    let block_task = vector_u32(block_task_section, vector_len(block_task_section)?, "")?;
    let n_blocks = block_task.len();
    if n_blocks as u64 > limits.max_blocks {
        return fail(
            ErrorCode::LimitExceeded,
            FieldId::BlockTask,
            format!(
                "block_task has {n_blocks} blocks; the limit max_blocks is {}",
                limits.max_blocks
            ),
        );
    }
    let target_weights = table
        .get(FieldId::TargetWeights)
        .map(|s| vector_f32(s, n_targets, "one per target row"))
        .transpose()?;
    let target_tasks = table
        .get(FieldId::TargetTasks)
        .map(|s| vector_u32(s, n_targets, "one per target row"))
        .transpose()?;
    let block_weight = table
        .get(FieldId::BlockWeight)
        .map(|s| vector_f32(s, n_blocks, "one per block"))
        .transpose()?;
    let n_tasks = params.n_tasks as usize;
    let task_counts = table
        .get(FieldId::TaskCounts)
        .map(|s| vector_u32(s, n_tasks, "one per task (n_tasks)"))
        .transpose()?;

    for (field, data) in [
        (FieldId::Targets, targets.data),
        (FieldId::Conditioning, conditioning.data),
        (FieldId::Candidates, candidates.data),
    ] {
        check_finite(field, data)?;
    }
    for (field, data) in [
        (FieldId::TargetWeights, target_weights),
        (FieldId::BlockWeight, block_weight),
    ] {
        if let Some(w) = data {
            check_finite(field, w)?;
            check_non_negative(field, w)?;
        }
    }
    check_blocks(candidate_block, n_blocks)?;
    check_ids(FieldId::BlockTask, block_task, params.n_tasks)?;
    if let Some(t) = target_tasks {
        check_ids(FieldId::TargetTasks, t, params.n_tasks)?;
    }

    Ok(RankRequestView {
        params,
        conditioning,
        targets,
        target_weights,
        target_tasks,
        candidates,
        candidate_block,
        block_task,
        block_weight,
        task_counts,
    })
}

fn check_envelope(header: &RequestHeader, limits: &Limits) -> Result<(), WireError> {
    if header.magic != REQUEST_MAGIC {
        return fail(
            ErrorCode::BadMagic,
            FieldId::Header,
            format!("magic is {:#010x}, expected {REQUEST_MAGIC:#010x} (b\"AMFq\"): not an amf-selector request", header.magic),
        );
    }
    if header.protocol_version != PROTOCOL_VERSION {
        return fail(
            ErrorCode::VersionMismatch,
            FieldId::Header,
            format!(
                "client speaks protocol version {}, this selector speaks {PROTOCOL_VERSION}: upgrade the older side",
                header.protocol_version
            ),
        );
    }
    if RequestKind::from_code(header.kind).is_none() {
        return fail(
            ErrorCode::Unsupported,
            FieldId::Kind,
            format!("request kind {} is not supported (rank = 1)", header.kind),
        );
    }
    if header.payload_bytes > limits.max_request_bytes {
        return fail(
            ErrorCode::LimitExceeded,
            FieldId::Payload,
            format!(
                "request is {} bytes; the limit max_request_bytes is {}",
                header.payload_bytes, limits.max_request_bytes
            ),
        );
    }
    Ok(())
}

fn check_params(
    header: &RequestHeader,
    limits: &Limits,
    defaults: &ParamDefaults,
) -> Result<RankParams, WireError> {
    let objective = Objective::from_code(header.objective).ok_or_else(|| {
        WireError::new(
            ErrorCode::BadParameter,
            FieldId::ObjectiveParam,
            format!("objective code {} is unknown (amf 0, vtl 1, uncertainty 2, uniform 3, rebalance 4)", header.objective),
        )
    })?;
    let positive = |value: f64, default: f64, field: FieldId| -> Result<f64, WireError> {
        let v = if value == 0.0 { default } else { value };
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            fail(
                ErrorCode::BadParameter,
                field,
                format!(
                    "{} must be finite and > 0 (0 selects the default), got {value}",
                    field.name()
                ),
            )
        }
    };
    let noise_var = positive(header.noise_var, defaults.noise_var, FieldId::NoiseVar)?;
    let prior_var = positive(header.prior_var, defaults.prior_var, FieldId::PriorVar)?;
    let normalize = match header.normalize {
        0 => false,
        1 => true,
        other => {
            return fail(
                ErrorCode::BadParameter,
                FieldId::Normalize,
                format!("normalize must be 0 or 1, got {other}"),
            )
        }
    };
    let batch_size = header.batch_size.max(1);
    if batch_size > limits.max_batch {
        return fail(
            ErrorCode::LimitExceeded,
            FieldId::BatchSize,
            format!(
                "batch_size is {batch_size}; the limit max_batch is {}",
                limits.max_batch
            ),
        );
    }
    if header.n_tasks == 0 {
        return fail(
            ErrorCode::BadParameter,
            FieldId::NTasks,
            "n_tasks must be at least 1",
        );
    }
    if header.n_tasks > limits.max_tasks {
        return fail(
            ErrorCode::LimitExceeded,
            FieldId::NTasks,
            format!(
                "n_tasks is {}; the limit max_tasks is {}",
                header.n_tasks, limits.max_tasks
            ),
        );
    }
    Ok(RankParams {
        objective,
        noise_var,
        prior_var,
        normalize,
        batch_size,
        seed: header.seed,
        n_tasks: header.n_tasks,
    })
}

fn vector_len(s: &Section<'_>) -> Result<usize, WireError> {
    match s.shape {
        [n] => Ok(*n as usize),
        other => fail(
            ErrorCode::BadShape,
            s.field,
            format!("{} must be 1-D, got shape {other:?}", s.field.name()),
        ),
    }
}

fn check_vector_shape(s: &Section<'_>, len: usize, what: &str) -> Result<(), WireError> {
    let got = vector_len(s)?;
    if got != len {
        let what = if what.is_empty() {
            String::new()
        } else {
            format!(" ({what})")
        };
        return fail(
            ErrorCode::BadShape,
            s.field,
            format!("{} must have length {len}{what}, got {got}", s.field.name()),
        );
    }
    Ok(())
}

fn vector_u32<'a>(s: &Section<'a>, len: usize, what: &str) -> Result<&'a [u32], WireError> {
    let data = s.u32()?;
    check_vector_shape(s, len, what)?;
    Ok(data)
}

fn vector_f32<'a>(s: &Section<'a>, len: usize, what: &str) -> Result<&'a [f32], WireError> {
    let data = s.f32()?;
    check_vector_shape(s, len, what)?;
    Ok(data)
}

fn matrix<'a>(
    s: &Section<'a>,
    dim: Option<usize>,
    limits: &Limits,
) -> Result<MatrixView<'a, f32>, WireError> {
    let name = s.field.name();
    let data = s.f32()?;
    let [rows, cols] = *s.shape else {
        return fail(
            ErrorCode::BadShape,
            s.field,
            format!("{name} must be 2-D [rows, d], got shape {:?}", s.shape),
        );
    };
    if rows > limits.max_rows {
        return fail(
            ErrorCode::LimitExceeded,
            s.field,
            format!(
                "{name} has {rows} rows; the limit max_rows is {}",
                limits.max_rows
            ),
        );
    }
    if cols > limits.max_dim {
        return fail(
            ErrorCode::LimitExceeded,
            s.field,
            format!(
                "{name} has d = {cols}; the limit max_dim is {}",
                limits.max_dim
            ),
        );
    }
    match dim {
        None if cols == 0 => {
            return fail(
                ErrorCode::BadShape,
                s.field,
                format!("{name} must have d ≥ 1 columns"),
            )
        }
        Some(d) if cols as usize != d => {
            return fail(
                ErrorCode::BadShape,
                s.field,
                format!("{name} has d = {cols} columns but targets have d = {d}"),
            )
        }
        _ => {}
    }
    MatrixView::new(data, rows as usize, cols as usize).ok_or_else(|| {
        WireError::new(
            ErrorCode::BadShape,
            s.field,
            format!("{name}'s shape disagrees with its length"),
        )
    })
}

/// First non-finite element, found with a branch-free pass per chunk so the common (clean) case
/// runs at memory speed.
fn check_finite(field: FieldId, data: &[f32]) -> Result<(), WireError> {
    const EXPONENT: u32 = 0x7f80_0000;
    for (chunk_index, chunk) in data.chunks(4096).enumerate() {
        let bad = chunk
            .iter()
            .fold(false, |acc, v| acc | (v.to_bits() & EXPONENT == EXPONENT));
        if bad {
            let i = chunk.iter().position(|v| !v.is_finite()).unwrap_or(0) + chunk_index * 4096;
            return fail(
                ErrorCode::NonFinite,
                field,
                format!("{} holds {} at flat index {i}", field.name(), data[i]),
            );
        }
    }
    Ok(())
}

fn check_non_negative(field: FieldId, data: &[f32]) -> Result<(), WireError> {
    match data.iter().position(|&w| w < 0.0) {
        Some(i) => fail(
            ErrorCode::NegativeValue,
            field,
            format!("{} must be ≥ 0, got {} at index {i}", field.name(), data[i]),
        ),
        None => Ok(()),
    }
}

fn check_ids(field: FieldId, ids: &[u32], n_tasks: u32) -> Result<(), WireError> {
    match ids.iter().position(|&t| t >= n_tasks) {
        Some(i) => fail(
            ErrorCode::OutOfRange,
            field,
            format!(
                "{}[{i}] = {} is not a task id: n_tasks is {n_tasks}",
                field.name(),
                ids[i]
            ),
        ),
        None => Ok(()),
    }
}

/// `candidate_block` must enumerate blocks 0..K-1 in order, each with at least one row.
fn check_blocks(candidate_block: &[u32], n_blocks: usize) -> Result<(), WireError> {
    let field = FieldId::CandidateBlock;
    let mut expected_next = 0u64;
    for (i, &b) in candidate_block.iter().enumerate() {
        let b = b as u64;
        if b >= n_blocks as u64 {
            return fail(
                ErrorCode::OutOfRange,
                field,
                format!(
                    "candidate_block[{i}] = {b} but there are {n_blocks} blocks (len(block_task))"
                ),
            );
        }
        if b + 1 < expected_next {
            return fail(
                ErrorCode::BadShape,
                field,
                format!(
                    "candidate_block must be non-decreasing: candidate_block[{i}] = {b} after {}",
                    expected_next - 1
                ),
            );
        }
        if b > expected_next {
            return fail(
                ErrorCode::BadShape,
                field,
                format!(
                    "block {expected_next} has no rows (candidate_block jumps to {b} at index {i})"
                ),
            );
        }
        expected_next = b + 1;
    }
    if expected_next != n_blocks as u64 {
        return fail(
            ErrorCode::BadShape,
            field,
            format!("blocks {expected_next}..{n_blocks} have no rows: every block of block_task needs at least one candidate row"),
        );
    }
    Ok(())
}
