//! The seed corpus of the fuzz targets in `fuzz/`: real encoded requests of every kind, the
//! session kinds included (and
//! a few malformed ones close to the boundaries), and real encoded answers (successes of every
//! shape, with and without the GP and sampling sections, and errors), in the targets' input format (header
//! bytes, then payload bytes). The answers are built from fixed outcomes, not by the engine, so
//! that a change of the engine's arithmetic leaves the corpus as it is.
//!
//! The test checks that `fuzz/corpus/` holds these seeds (`scripts/fuzz.sh` runs it first);
//! `AMF_WRITE_FUZZ_CORPUS=1 cargo test --release --test fuzz_corpus` (re)writes them.

mod support;

use std::path::Path;

use amf_bridge::error::WireError;
use amf_bridge::outcome::{
    Answer, ComputeDevice, ComputeMode, CrossPrecision, DeviceFallback, DeviceReport, RankOutcome,
    RankedTask, SamplingSummary, TaskDiagnostics, Timings,
};
use amf_bridge::request::{
    encode_session_append, encode_session_close, SessionKappa, SessionOpenRequest,
};
use amf_bridge::response::{encode_answer, error_response};
use amf_bridge::shard::{
    encode_shard_close, encode_shard_progress, encode_shard_step, Reductions, ShardIndex,
    ShardProgress,
};
use amf_bridge::view::Objective;
use amf_bridge::wire::{
    ErrorCode, FieldId, RequestHeader, RequestKind, ResponseHeader, PROTOCOL_VERSION,
};
use support::*;

fn request_bytes(header: &RequestHeader, payload: &[u64]) -> Vec<u8> {
    let mut out = bytemuck::bytes_of(header).to_vec();
    out.extend_from_slice(bytemuck::cast_slice(payload));
    out
}

fn response_bytes(header: &ResponseHeader, payload: &[u64]) -> Vec<u8> {
    let mut out = bytemuck::bytes_of(header).to_vec();
    out.extend_from_slice(bytemuck::cast_slice(payload));
    out
}

/// (name, header, payload) of every seed request.
fn requests() -> Vec<(String, RequestHeader, Vec<u64>)> {
    let mut out = Vec::new();
    for (i, objective) in Objective::ALL.iter().enumerate() {
        let (h, p) = request(i as u64, 12 + 4 * i, 3 + i, *objective).encode(i as u64 + 1);
        out.push((format!("rank-{}", objective.name()), h, p));
    }
    let mut bare = request(9, 6, 2, Objective::Amf);
    bare.conditioning = None;
    bare.target_tasks = None;
    bare.block_weight = None;
    bare.task_counts = None;
    let (h, p) = bare.encode(20);
    out.push(("rank-minimal".into(), h, p));
    let (h, p) = pool_request().encode(21);
    out.push(("pool".into(), h, p));
    let (h, p) = gp_request().encode(22);
    out.push(("gp".into(), h, p));
    let (mut h, p) = request(3, 8, 2, Objective::Vtl).encode(23);
    h.kind = RequestKind::Ping.code();
    out.push(("ping".into(), h, p));
    // Near misses: one field off each.
    let (mut h, p) = request(4, 8, 2, Objective::Amf).encode(24);
    h.protocol_version = PROTOCOL_VERSION + 1;
    out.push(("bad-version".into(), h, p));
    let (mut h, p) = request(5, 8, 2, Objective::Amf).encode(25);
    h.sections[1].offset += 8;
    out.push(("bad-offset".into(), h, p));
    let (mut h, p) = request(6, 8, 2, Objective::Amf).encode(26);
    h.payload_bytes -= 4;
    out.push(("truncated".into(), h, p));
    // The session kinds, at d = 8 (one of the dimensions the fuzz target tries).
    let session = request(7, 10, 8, Objective::Amf);
    let open = SessionOpenRequest {
        conditioning: session.conditioning.clone().unwrap(),
        kappa: SessionKappa::Targets(session.targets.clone()),
        noise_var: None,
        prior_var: None,
    };
    let (h, p) = open.encode(27);
    out.push(("session-open".into(), h, p));
    let (h, p) = encode_session_append(28, 1 << 32 | 1, &session.targets);
    out.push(("session-append".into(), h, p));
    let (h, p) = session.encode_session_rank(29, 1 << 32 | 1);
    out.push(("session-rank".into(), h, p));
    let (h, p) = encode_session_close(30, 1 << 32 | 1);
    out.push(("session-close".into(), h, p));
    // The sharded kinds: an opening of each body (one with an empty shard), a step with every
    // reduction, a close.
    let shard = ShardIndex { index: 1, count: 3 };
    let (h, p) = request(8, 10, 8, Objective::Amf).encode_shard_open(31, shard);
    out.push(("shard-open".into(), h, p));
    let mut empty = request(8, 0, 8, Objective::Vtl);
    empty.target_tasks = Some(vec![]);
    let (h, p) = empty.encode_shard_open(32, ShardIndex { index: 0, count: 2 });
    out.push(("shard-open-empty".into(), h, p));
    let (h, p) = pool_request().encode_shard_open(33, shard);
    out.push(("shard-pool-open".into(), h, p));
    let reductions = Reductions {
        sum: vec![1.5, 2.0, -0.25],
        max: vec![0.0, -3.0],
        values: Some((vec![2.0, 1.0, 4.0, 0.5, 1.0], vec![2, 0, 3])),
        rows: Some(((0..24).map(|i| i as f32 * 0.1).collect(), vec![1, 0, 2])),
        row_width: 8,
    };
    let (h, p) = encode_shard_step(34, 1 << 32 | 2, 4, &reductions);
    out.push(("shard-step".into(), h, p));
    let (h, p) = encode_shard_close(35, 1 << 32 | 2);
    out.push(("shard-close".into(), h, p));
    out
}

/// (name, header, payload) of every seed answer.
fn answers() -> Vec<(String, ResponseHeader, Vec<u64>)> {
    let outcome = |tasks: u32, picks: Vec<u32>| RankOutcome {
        ranking: (0..tasks)
            .map(|t| RankedTask {
                task: (t * 7) % tasks,
                score: 1.0 / (1.0 + t as f64),
            })
            .collect(),
        picks,
        diagnostics: (0..tasks)
            .map(|t| TaskDiagnostics {
                task: t,
                mean_posterior_variance: 0.5 / (1.0 + t as f64),
                effective_sample_size: 1.0 + t as f64,
                n_targets: 3 * t,
            })
            .collect(),
        mode: ComputeMode::Exact,
        sampling: None,
        timings: Timings {
            decode_us: 1.0,
            compute_us: 2.0,
            encode_us: 0.5,
        },
        device: DeviceReport::default(),
    };
    let mut out = Vec::new();
    for (name, answer) in [
        ("rank-3", Answer::from(outcome(3, vec![0, 2]))),
        ("rank-1", Answer::from(outcome(1, vec![0]))),
        ("rank-40", Answer::from(outcome(40, (0..16).collect()))),
        (
            "gp",
            Answer {
                outcome: outcome(5, vec![4, 4, 1]),
                kernel_residual: Some(1e-9),
                feature_rank: Some(12),
            },
        ),
        (
            "sampled",
            Answer::from(RankOutcome {
                mode: ComputeMode::Sampled,
                sampling: Some(SamplingSummary {
                    sampled_targets: 270,
                    total_targets: 3000,
                    score_stderr: vec![0.01, 0.02, 0.0, 0.03],
                    top_pick_confidence: 0.97,
                }),
                ..outcome(4, vec![1, 3])
            }),
        ),
        (
            "gpu",
            Answer::from(RankOutcome {
                device: DeviceReport {
                    device: ComputeDevice::Cuda,
                    precision: CrossPrecision::Tf32,
                    fallback: DeviceFallback::None,
                },
                ..outcome(6, vec![5, 0])
            }),
        ),
        (
            "gpu-fallback",
            Answer::from(RankOutcome {
                device: DeviceReport {
                    device: ComputeDevice::Cpu,
                    precision: CrossPrecision::F32,
                    fallback: DeviceFallback::Memory,
                },
                ..outcome(2, vec![1])
            }),
        ),
    ] {
        let (h, p) = encode_answer(7, &answer);
        out.push((name.to_string(), h, p));
    }
    for (name, progress) in [
        (
            "shard-progress",
            ShardProgress {
                next_step: 3,
                sum: vec![0.5, 0.25, 2.0],
                max: vec![-1.0],
                values: vec![1.0, 2.0],
                rows: (0..12).map(|i| i as f32).collect(),
                row_width: 4,
            },
        ),
        (
            "shard-progress-sum",
            ShardProgress {
                next_step: 7,
                sum: vec![0.125; 9],
                ..ShardProgress::default()
            },
        ),
    ] {
        let (h, p) = encode_shard_progress(8, 1 << 32 | 2, &progress);
        out.push((name.to_string(), h, p));
    }
    for (name, code, field) in [
        ("error-non-finite", ErrorCode::NonFinite, FieldId::Targets),
        (
            "error-unknown-ranking",
            ErrorCode::UnknownRanking,
            FieldId::RankingId,
        ),
        ("error-limit", ErrorCode::LimitExceeded, FieldId::Payload),
        ("error-internal", ErrorCode::Internal, FieldId::Payload),
    ] {
        let error = WireError::new(code, field, format!("{} is wrong here", field.name()));
        out.push((name.to_string(), error_response(9, &error), vec![0]));
    }
    out
}

fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let mut out = Vec::new();
    for (name, header, payload) in requests() {
        let bytes = request_bytes(&header, &payload);
        out.push(("decode_request", name.clone(), bytes.clone()));
        out.push(("section_table", name, bytes));
    }
    for (name, header, payload) in answers() {
        out.push(("decode_response", name, response_bytes(&header, &payload)));
    }
    out
}

#[test]
fn fuzz_seed_corpus_is_current() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
    let write = std::env::var("AMF_WRITE_FUZZ_CORPUS").as_deref() == Ok("1");
    let mut stale = Vec::new();
    for (target, name, bytes) in seeds() {
        let path = root.join(target).join(format!("seed-{name}"));
        if std::fs::read(&path).ok().as_deref() == Some(&bytes[..]) {
            continue;
        }
        if write {
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, &bytes).unwrap();
        } else {
            stale.push(path.display().to_string());
        }
    }
    assert!(
        stale.is_empty(),
        "fuzz seeds missing or out of date (the wire format changed?): {stale:?}; regenerate with \
         `AMF_WRITE_FUZZ_CORPUS=1 cargo test --release --test fuzz_corpus`"
    );
}
