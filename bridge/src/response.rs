//! Responses: an answer or an error, written by the selector and read by the Rust client.

use crate::error::{fail, WireError};
use crate::outcome::{
    Answer, ComputeDevice, ComputeMode, CrossPrecision, DeviceFallback, DeviceReport, RankOutcome,
    RankedTask, SamplingSummary, TaskDiagnostics, Timings,
};
use crate::sections::{SectionTable, SectionWriter};
use crate::wire::{
    ErrorCode, FieldId, ResponseHeader, MESSAGE_CAPACITY, PROTOCOL_VERSION, RESPONSE_MAGIC,
};

/// Fields a response may carry.
pub fn is_response_field(field: FieldId) -> bool {
    (32..64).contains(&field.code())
}

pub(crate) fn empty_header(request_id: u64) -> ResponseHeader {
    let mut header: ResponseHeader = bytemuck::Zeroable::zeroed();
    header.magic = RESPONSE_MAGIC;
    header.protocol_version = PROTOCOL_VERSION;
    header.request_id = request_id;
    header
}

/// Copies `message` into the fixed buffer, cutting at a UTF-8 boundary if it is too long.
fn write_message(buffer: &mut [u8; MESSAGE_CAPACITY], message: &str) {
    let mut end = message.len().min(MESSAGE_CAPACITY - 1);
    while !message.is_char_boundary(end) {
        end -= 1;
    }
    buffer[..end].copy_from_slice(&message.as_bytes()[..end]);
}

/// The header of an error response (its payload is empty).
pub fn error_response(request_id: u64, error: &WireError) -> ResponseHeader {
    let mut header = empty_header(request_id);
    header.status = error.code.code();
    header.error_field = error.field.code();
    write_message(&mut header.message, &error.message);
    header
}

/// The header of a successful answer without results (a `ping`).
pub fn empty_success(request_id: u64) -> ResponseHeader {
    empty_header(request_id)
}

/// The header and payload words of a successful response.
pub fn encode_outcome(request_id: u64, outcome: &RankOutcome) -> (ResponseHeader, Vec<u64>) {
    encode_with(request_id, outcome, |_| {})
}

/// The header and payload words of a successful response to any kind: the outcome's sections
/// plus the scalar sections `kernel_residual` (f64) and `feature_rank` (u32) where present.
pub fn encode_answer(request_id: u64, answer: &Answer) -> (ResponseHeader, Vec<u64>) {
    encode_with(request_id, &answer.outcome, |writer| {
        if let Some(residual) = answer.kernel_residual {
            writer.push_f64(FieldId::KernelResidual, &[], &[residual]);
        }
        if let Some(rank) = answer.feature_rank {
            writer.push_u32(FieldId::FeatureRank, &[], &[rank]);
        }
    })
}

fn encode_with(
    request_id: u64,
    outcome: &RankOutcome,
    extra: impl FnOnce(&mut SectionWriter),
) -> (ResponseHeader, Vec<u64>) {
    let mut writer = SectionWriter::new();
    let n = outcome.ranking.len();
    let tasks: Vec<u32> = outcome.ranking.iter().map(|r| r.task).collect();
    let scores: Vec<f64> = outcome.ranking.iter().map(|r| r.score).collect();
    writer.push_u32(FieldId::RankingTask, &[n], &tasks);
    writer.push_f64(FieldId::RankingScore, &[n], &scores);
    writer.push_u32(FieldId::Picks, &[outcome.picks.len()], &outcome.picks);
    let t = outcome.diagnostics.len();
    let column = |f: fn(&TaskDiagnostics) -> f64| -> Vec<f64> {
        outcome.diagnostics.iter().map(f).collect()
    };
    writer.push_f64(
        FieldId::DiagMeanVariance,
        &[t],
        &column(|d| d.mean_posterior_variance),
    );
    writer.push_f64(
        FieldId::DiagEffectiveSampleSize,
        &[t],
        &column(|d| d.effective_sample_size),
    );
    let counts: Vec<u32> = outcome.diagnostics.iter().map(|d| d.n_targets).collect();
    writer.push_u32(FieldId::DiagTargetCount, &[t], &counts);
    if let Some(sampling) = &outcome.sampling {
        writer.push_f64(FieldId::ScoreStderr, &[n], &sampling.score_stderr);
        // Counts travel as f64: exact below 2^53, and the section table has no u64 dtype.
        writer.push_f64(
            FieldId::SampledTargets,
            &[],
            &[sampling.sampled_targets as f64],
        );
        writer.push_f64(FieldId::TotalTargets, &[], &[sampling.total_targets as f64]);
        writer.push_f64(
            FieldId::TopPickConfidence,
            &[],
            &[sampling.top_pick_confidence],
        );
    }
    let device = &outcome.device;
    writer.push_u32(FieldId::ComputeDevice, &[], &[device.device.code()]);
    writer.push_u32(FieldId::CrossPrecision, &[], &[device.precision.code()]);
    writer.push_u32(FieldId::DeviceFallback, &[], &[device.fallback.code()]);
    extra(&mut writer);

    let mut header = empty_header(request_id);
    header.mode = outcome.mode.code();
    header.decode_seconds = outcome.timings.decode_us * 1e-6;
    header.compute_seconds = outcome.timings.compute_us * 1e-6;
    header.encode_seconds = outcome.timings.encode_us * 1e-6;
    header.payload_bytes = writer.payload_bytes();
    let (payload, sections, n_sections) = writer.finish();
    header.sections = sections;
    header.n_sections = n_sections;
    (header, payload)
}

/// What the answers to `session_open`, `session_append` and `session_close` say about the
/// session: its id, its fixed κ, the rows it holds and the bytes its posterior takes (after
/// `session_close`: the values it had when it was closed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionInfo {
    /// The session's id.
    pub session_id: u64,
    /// Its kernel normaliser κ, fixed at open.
    pub kappa: f64,
    /// Conditioning rows it holds.
    pub rows: u64,
    /// Bytes its posterior takes.
    pub bytes: u64,
}

/// The header and payload words of a successful session answer (no ranking).
pub fn encode_session_info(request_id: u64, info: &SessionInfo) -> (ResponseHeader, Vec<u64>) {
    let mut writer = SectionWriter::new();
    writer.push_f64(FieldId::SessionKappa, &[], &[info.kappa]);
    // f64 holds every count below 2^53 exactly; the wire has no u64 dtype.
    writer.push_f64(FieldId::SessionRows, &[], &[info.rows as f64]);
    writer.push_f64(FieldId::SessionBytes, &[], &[info.bytes as f64]);
    let mut header = empty_header(request_id);
    header.session_id = info.session_id;
    header.payload_bytes = writer.payload_bytes();
    let (payload, sections, n_sections) = writer.finish();
    header.sections = sections;
    header.n_sections = n_sections;
    (header, payload)
}

/// Reads the answer to a session request without a ranking: `Ok(info)`, or the selector's
/// error as `Err`.
pub fn decode_session_info(
    header: &ResponseHeader,
    payload: &[u8],
) -> Result<SessionInfo, WireError> {
    check_answer_status(header)?;
    let table = SectionTable::parse(
        &header.sections,
        header.n_sections,
        payload,
        header.payload_bytes,
        is_response_field,
    )?;
    let scalar = |field: FieldId| -> Result<f64, WireError> {
        match table.require(field)?.f64()? {
            [v] => Ok(*v),
            _ => fail(
                ErrorCode::BadShape,
                field,
                format!("{} must be a scalar", field.name()),
            ),
        }
    };
    Ok(SessionInfo {
        session_id: header.session_id,
        kappa: scalar(FieldId::SessionKappa)?,
        rows: scalar(FieldId::SessionRows)? as u64,
        bytes: scalar(FieldId::SessionBytes)? as u64,
    })
}

/// Magic and status of a response: the selector's error as `Err`.
pub(crate) fn check_answer_status(header: &ResponseHeader) -> Result<(), WireError> {
    if header.magic != RESPONSE_MAGIC {
        return fail(
            ErrorCode::BadMagic,
            FieldId::Header,
            "response magic is wrong: not an amf-selector response",
        );
    }
    if header.status != 0 {
        let code = ErrorCode::from_code(header.status).unwrap_or(ErrorCode::Internal);
        let field = FieldId::from_code(header.error_field).unwrap_or(FieldId::Header);
        return Err(WireError::new(code, field, message_of(header)));
    }
    Ok(())
}

/// The message of a response header (up to the first NUL).
pub fn message_of(header: &ResponseHeader) -> String {
    let end = header
        .message
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(MESSAGE_CAPACITY);
    String::from_utf8_lossy(&header.message[..end]).into_owned()
}

/// Reads a response: `Ok(outcome)`, or the selector's error as `Err`.
pub fn decode_response(header: &ResponseHeader, payload: &[u8]) -> Result<RankOutcome, WireError> {
    decode_answer(header, payload).map(|a| a.outcome)
}

/// Reads a response with the sections only some kinds carry: `Ok(answer)`, or the selector's
/// error as `Err`.
pub fn decode_answer(header: &ResponseHeader, payload: &[u8]) -> Result<Answer, WireError> {
    check_answer_status(header)?;
    let table = SectionTable::parse(
        &header.sections,
        header.n_sections,
        payload,
        header.payload_bytes,
        is_response_field,
    )?;
    let tasks = table.require(FieldId::RankingTask)?.u32()?;
    let scores = table.require(FieldId::RankingScore)?.f64()?;
    if tasks.len() != scores.len() {
        return fail(
            ErrorCode::BadShape,
            FieldId::RankingScore,
            "ranking_score and ranking_task differ in length",
        );
    }
    let picks = table.require(FieldId::Picks)?.u32()?.to_vec();
    let mean_var = table.require(FieldId::DiagMeanVariance)?.f64()?;
    let ess = table.require(FieldId::DiagEffectiveSampleSize)?.f64()?;
    let counts = table.require(FieldId::DiagTargetCount)?.u32()?;
    if mean_var.len() != ess.len() || ess.len() != counts.len() {
        return fail(
            ErrorCode::BadShape,
            FieldId::DiagMeanVariance,
            "diagnostic arrays differ in length",
        );
    }
    let scalar_f64 = |field: FieldId| -> Result<Option<f64>, WireError> {
        table
            .get(field)
            .map(|s| match s.f64()? {
                [v] => Ok(*v),
                _ => fail(
                    ErrorCode::BadShape,
                    field,
                    format!("{} must be a scalar", field.name()),
                ),
            })
            .transpose()
    };
    let kernel_residual = scalar_f64(FieldId::KernelResidual)?;
    let mode = ComputeMode::from_code(header.mode).ok_or_else(|| {
        WireError::new(
            ErrorCode::BadParameter,
            FieldId::Header,
            format!(
                "unknown compute mode {} in the response header",
                header.mode
            ),
        )
    })?;
    let sampling = match mode {
        ComputeMode::Exact => None,
        ComputeMode::Sampled => {
            let stderr = table.require(FieldId::ScoreStderr)?.f64()?;
            if stderr.len() != tasks.len() {
                return fail(
                    ErrorCode::BadShape,
                    FieldId::ScoreStderr,
                    "score_stderr and ranking_task differ in length",
                );
            }
            let count = |field: FieldId| -> Result<u64, WireError> {
                match scalar_f64(field)? {
                    Some(v) if v >= 0.0 && v.fract() == 0.0 && v < 2f64.powi(53) => Ok(v as u64),
                    Some(v) => fail(
                        ErrorCode::BadShape,
                        field,
                        format!("{} must be a count, got {v}", field.name()),
                    ),
                    None => fail(
                        ErrorCode::MissingField,
                        field,
                        format!("a sampled response needs {}", field.name()),
                    ),
                }
            };
            Some(SamplingSummary {
                sampled_targets: count(FieldId::SampledTargets)?,
                total_targets: count(FieldId::TotalTargets)?,
                score_stderr: stderr.to_vec(),
                top_pick_confidence: scalar_f64(FieldId::TopPickConfidence)?.ok_or_else(|| {
                    WireError::new(
                        ErrorCode::MissingField,
                        FieldId::TopPickConfidence,
                        "a sampled response needs top_pick_confidence",
                    )
                })?,
            })
        }
    };
    let feature_rank = table
        .get(FieldId::FeatureRank)
        .map(|s| match s.u32()? {
            [v] => Ok(*v),
            _ => fail(
                ErrorCode::BadShape,
                FieldId::FeatureRank,
                "feature_rank must be a scalar",
            ),
        })
        .transpose()?;
    let device = decode_device(&table)?;
    let outcome = RankOutcome {
        ranking: tasks
            .iter()
            .zip(scores)
            .map(|(&task, &score)| RankedTask { task, score })
            .collect(),
        picks,
        diagnostics: (0..counts.len())
            .map(|i| TaskDiagnostics {
                task: i as u32,
                mean_posterior_variance: mean_var[i],
                effective_sample_size: ess[i],
                n_targets: counts[i],
            })
            .collect(),
        mode,
        sampling,
        timings: Timings {
            decode_us: header.decode_seconds * 1e6,
            compute_us: header.compute_seconds * 1e6,
            encode_us: header.encode_seconds * 1e6,
        },
        device,
    };
    Ok(Answer {
        outcome,
        kernel_residual,
        feature_rank,
    })
}

/// The three device scalars of a ranking (required from protocol v3 on).
fn decode_device(table: &SectionTable<'_>) -> Result<DeviceReport, WireError> {
    let code = |field: FieldId| -> Result<u32, WireError> {
        match table.require(field)?.u32()? {
            [v] => Ok(*v),
            _ => fail(
                ErrorCode::BadShape,
                field,
                format!("{} must be a scalar", field.name()),
            ),
        }
    };
    let unknown = |field: FieldId, value: u32| {
        WireError::new(
            ErrorCode::BadParameter,
            field,
            format!("unknown {} code {value}", field.name()),
        )
    };
    let device = code(FieldId::ComputeDevice)?;
    let precision = code(FieldId::CrossPrecision)?;
    let fallback = code(FieldId::DeviceFallback)?;
    Ok(DeviceReport {
        device: ComputeDevice::from_code(device)
            .ok_or_else(|| unknown(FieldId::ComputeDevice, device))?,
        precision: CrossPrecision::from_code(precision)
            .ok_or_else(|| unknown(FieldId::CrossPrecision, precision))?,
        fallback: DeviceFallback::from_code(fallback)
            .ok_or_else(|| unknown(FieldId::DeviceFallback, fallback))?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn words_as_bytes(words: &[u64]) -> Vec<u8> {
        words.iter().flat_map(|w| w.to_le_bytes()).collect()
    }

    fn outcome(mode: ComputeMode, sampling: Option<SamplingSummary>) -> RankOutcome {
        RankOutcome {
            ranking: vec![
                RankedTask {
                    task: 2,
                    score: 0.5,
                },
                RankedTask {
                    task: 0,
                    score: 0.25,
                },
            ],
            picks: vec![2],
            diagnostics: (0..3)
                .map(|task| TaskDiagnostics {
                    task,
                    mean_posterior_variance: 0.1,
                    effective_sample_size: f64::NAN,
                    n_targets: 5,
                })
                .collect(),
            mode,
            sampling,
            timings: Timings::default(),
            device: DeviceReport::default(),
        }
    }

    #[test]
    fn the_device_report_round_trips_and_unknown_codes_are_refused() {
        let mut sent = outcome(ComputeMode::Exact, None);
        sent.device = DeviceReport {
            device: ComputeDevice::Cuda,
            precision: CrossPrecision::Tf32,
            fallback: DeviceFallback::None,
        };
        let (header, words) = encode_outcome(8, &sent);
        let got = decode_response(&header, &words_as_bytes(&words)).unwrap();
        assert_eq!(got.device, sent.device);
        for fallback in DeviceFallback::ALL {
            sent.device.fallback = *fallback;
            let (header, words) = encode_outcome(9, &sent);
            let got = decode_response(&header, &words_as_bytes(&words)).unwrap();
            assert_eq!(got.device.fallback, *fallback);
        }
        // A lying code in the compute_device section is refused with the field named.
        let (header, mut words) = encode_outcome(10, &sent);
        let entry = header.sections[..header.n_sections as usize]
            .iter()
            .find(|e| e.field == FieldId::ComputeDevice.code())
            .unwrap();
        let word = (entry.offset / 8) as usize;
        words[word] = 7;
        let err = decode_response(&header, &words_as_bytes(&words)).unwrap_err();
        assert_eq!(err.field, FieldId::ComputeDevice);
        assert!(
            err.message.contains("unknown compute_device code 7"),
            "{err:?}"
        );
    }

    #[test]
    fn sampled_answers_round_trip_with_their_standard_errors() {
        let sampling = SamplingSummary {
            sampled_targets: 271,
            total_targets: 3000,
            score_stderr: vec![0.02, 0.0],
            top_pick_confidence: 0.9,
        };
        let sent = outcome(ComputeMode::Sampled, Some(sampling.clone()));
        let (header, words) = encode_outcome(4, &sent);
        assert_eq!(header.mode, 1);
        let got = decode_response(&header, &words_as_bytes(&words)).unwrap();
        assert_eq!(got.mode, ComputeMode::Sampled);
        assert_eq!(got.sampling, Some(sampling));

        let (header, words) = encode_outcome(5, &outcome(ComputeMode::Exact, None));
        let got = decode_response(&header, &words_as_bytes(&words)).unwrap();
        assert_eq!((got.mode, got.sampling), (ComputeMode::Exact, None));
    }

    #[test]
    fn a_sampled_header_without_its_sections_or_an_unknown_mode_is_refused() {
        let (mut header, words) = encode_outcome(6, &outcome(ComputeMode::Exact, None));
        header.mode = ComputeMode::Sampled.code();
        let err = decode_response(&header, &words_as_bytes(&words)).unwrap_err();
        assert_eq!(
            (err.code, err.field),
            (ErrorCode::MissingField, FieldId::ScoreStderr)
        );
        header.mode = 7;
        let err = decode_response(&header, &words_as_bytes(&words)).unwrap_err();
        assert!(err.message.contains("unknown compute mode 7"), "{err:?}");
    }
}
