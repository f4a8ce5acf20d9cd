//! Pool and GP requests: every malformed field is refused with the right code and a message
//! naming the field and the limit; well-formed ones yield views equal to what was sent.

use amf_bridge::decode::{decode_gp_request, decode_pool_request, decode_request};
use amf_bridge::error::WireError;
use amf_bridge::limits::{Limits, ParamDefaults};
use amf_bridge::outcome::{Answer, ComputeMode, RankOutcome, RankedTask, TaskDiagnostics, Timings};
use amf_bridge::request::{
    GpOptions, GpRequest, OwnedMatrix, PoolOptions, PoolRequest, RankRequest, RequestParams,
    TrajectoryArrays,
};
use amf_bridge::response::{decode_answer, decode_response, encode_answer, encode_outcome};
use amf_bridge::view::{Kernel, DEFAULT_STATE_LENGTHSCALE, DEFAULT_TASK_LENGTHSCALE};
use amf_bridge::wire::{ErrorCode, FieldId, RequestHeader, RequestKind};

const T: usize = 3;
const S: usize = 5;
const D: usize = 4;

fn trajectories() -> TrajectoryArrays {
    TrajectoryArrays {
        pool_traj: vec![0, 0, 1, 2, 2],
        traj_task: vec![0, 1, 2],
        traj_loglik: OwnedMatrix::new((0..9).map(|i| -(i as f32)).collect(), 3, T),
        task_weights: Some(vec![1.0, 0.0, 2.0]),
    }
}

fn pool_request() -> PoolRequest {
    PoolRequest {
        pool_embeddings: (0..T * S * D).map(|i| (i % 11) as f32 * 0.1).collect(),
        pool_shape: [T, S, D],
        trajectories: trajectories(),
        conditioning: Some(OwnedMatrix::new(vec![0.5; 2 * D], 2, D)),
        task_counts: Some(vec![1, 0, 2]),
        params: RequestParams::default(),
        pool: PoolOptions {
            temperature: Some(0.5),
            max_proxies: 2,
        },
    }
}

fn gp_request() -> GpRequest {
    GpRequest {
        pool_states: OwnedMatrix::new((0..S * 2).map(|i| i as f32 * 0.3).collect(), S, 2),
        task_features: OwnedMatrix::new(vec![1.0, 0.0, 0.0, 1.0, -1.0, 0.0], T, 2),
        trajectories: trajectories(),
        conditioning: Some((OwnedMatrix::new(vec![0.1, 0.2, 0.3, 0.4], 2, 2), vec![2, 0])),
        task_counts: None,
        params: RequestParams::default(),
        pool: PoolOptions::default(),
        gp: GpOptions {
            kernel: Kernel::Matern52,
            state_lengthscale: Some(1.5),
            task_lengthscale: None,
        },
    }
}

fn limits() -> Limits {
    Limits::default()
}

fn check(
    kind: RequestKind,
    header: &RequestHeader,
    payload: &[u64],
    limits: &Limits,
) -> Result<(), WireError> {
    let bytes = bytemuck::cast_slice(payload);
    let defaults = ParamDefaults::default();
    match kind {
        RequestKind::Pool => decode_pool_request(header, bytes, limits, &defaults).map(|_| ()),
        RequestKind::Gp => decode_gp_request(header, bytes, limits, &defaults).map(|_| ()),
        _ => decode_request(header, bytes, limits, &defaults).map(|_| ()),
    }
}

fn expect_err(
    kind: RequestKind,
    header: &RequestHeader,
    payload: &[u64],
    limits: &Limits,
    code: ErrorCode,
    field: FieldId,
    text: &str,
) {
    let err = check(kind, header, payload, limits).expect_err("malformed request accepted");
    assert_eq!(
        (err.code, err.field),
        (code, field),
        "unexpected error: {err}"
    );
    let names_field = err.message.contains(field.name())
        || matches!(field, FieldId::Header | FieldId::Payload | FieldId::Kind);
    assert!(
        names_field,
        "message does not name {}: {}",
        field.name(),
        err.message
    );
    assert!(
        err.message.contains(text),
        "message lacks {text:?}: {}",
        err.message
    );
}

fn section(h: &RequestHeader, field: FieldId) -> usize {
    (0..h.n_sections as usize)
        .find(|&i| h.sections[i].field == field.code())
        .expect("section present")
}

fn pool_err(change: impl FnOnce(&mut PoolRequest), code: ErrorCode, field: FieldId, text: &str) {
    let mut r = pool_request();
    change(&mut r);
    let (h, p) = r.encode(1);
    expect_err(RequestKind::Pool, &h, &p, &limits(), code, field, text);
}

fn gp_err(change: impl FnOnce(&mut GpRequest), code: ErrorCode, field: FieldId, text: &str) {
    let mut r = gp_request();
    change(&mut r);
    let (h, p) = r.encode(1);
    expect_err(RequestKind::Gp, &h, &p, &limits(), code, field, text);
}

#[test]
fn well_formed_pool_request_decodes_to_identical_views() {
    let r = pool_request();
    let (h, p) = r.encode(9);
    let bytes = bytemuck::cast_slice(&p);
    let v = decode_pool_request(&h, bytes, &limits(), &ParamDefaults::default()).unwrap();
    assert_eq!(v.params.n_tasks, T as u32);
    assert_eq!(v.pool.temperature, 0.5);
    assert_eq!(v.pool.max_proxies, Some(2));
    assert_eq!((v.pool_embeddings.rows, v.pool_embeddings.cols), (T * S, D));
    assert_eq!(v.pool_embeddings.data, &r.pool_embeddings[..]);
    assert_eq!(
        v.task_embeddings(1).data,
        &r.pool_embeddings[S * D..2 * S * D]
    );
    assert_eq!(v.trajectories.pool_traj, &[0, 0, 1, 2, 2]);
    assert_eq!(v.trajectories.n_trajectories(), 3);
    assert_eq!(v.trajectories.traj_loglik.row(2), &[-6.0, -7.0, -8.0]);
    assert_eq!(v.trajectories.task_weights, Some(&[1.0f32, 0.0, 2.0][..]));
    assert_eq!(v.conditioning.unwrap().rows, 2);
    assert_eq!(v.task_counts, Some(&[1u32, 0, 2][..]));

    // Defaults: temperature 0 → 1, max_proxies 0 → all, conditioning absent → None, and an
    // explicitly empty conditioning is kept as zero rows.
    let mut r = pool_request();
    r.pool = PoolOptions::default();
    r.conditioning = None;
    let (h, p) = r.encode(1);
    let v = decode_pool_request(
        &h,
        bytemuck::cast_slice(&p),
        &limits(),
        &ParamDefaults::default(),
    )
    .unwrap();
    assert_eq!((v.pool.temperature, v.pool.max_proxies), (1.0, None));
    assert!(v.conditioning.is_none());
    let mut r = pool_request();
    r.conditioning = Some(OwnedMatrix::new(vec![], 0, D));
    let (h, p) = r.encode(1);
    let v = decode_pool_request(
        &h,
        bytemuck::cast_slice(&p),
        &limits(),
        &ParamDefaults::default(),
    )
    .unwrap();
    assert_eq!(v.conditioning.unwrap().rows, 0);
}

#[test]
fn well_formed_gp_request_decodes_to_identical_views() {
    let r = gp_request();
    let (h, p) = r.encode(3);
    assert_eq!(h.kind, RequestKind::Gp.code());
    assert_eq!(h.normalize, 0);
    let v = decode_gp_request(
        &h,
        bytemuck::cast_slice(&p),
        &limits(),
        &ParamDefaults::default(),
    )
    .unwrap();
    assert_eq!(v.gp.kernel, Kernel::Matern52);
    assert_eq!(v.gp.state_lengthscale, 1.5);
    assert_eq!(v.gp.task_lengthscale, DEFAULT_TASK_LENGTHSCALE);
    assert_eq!((v.pool_states.rows, v.pool_states.cols), (S, 2));
    assert_eq!(v.task_features.row(2), &[-1.0, 0.0]);
    let c = v.conditioning.unwrap();
    assert_eq!((c.states.rows, c.tasks), (2, &[2u32, 0][..]));
    assert!(!v.params.normalize);

    let mut r = gp_request();
    r.gp = GpOptions::default();
    r.conditioning = Some((OwnedMatrix::new(vec![], 0, 2), vec![]));
    let (h, p) = r.encode(3);
    let v = decode_gp_request(
        &h,
        bytemuck::cast_slice(&p),
        &limits(),
        &ParamDefaults::default(),
    )
    .unwrap();
    assert_eq!(v.gp.kernel, Kernel::Rbf);
    assert_eq!(v.gp.state_lengthscale, DEFAULT_STATE_LENGTHSCALE);
    assert_eq!(v.conditioning.unwrap().states.rows, 0);
}

#[test]
fn kinds_and_kernel_codes_are_stable() {
    assert_eq!(RequestKind::Pool.code(), 3);
    assert_eq!(RequestKind::Gp.code(), 4);
    assert_eq!(RequestKind::from_name("gp"), Some(RequestKind::Gp));
    assert_eq!(Kernel::Rbf.code(), 0);
    assert_eq!(Kernel::Matern52.code(), 1);
    assert_eq!(Kernel::from_name("matern52"), Some(Kernel::Matern52));
    assert_eq!(Kernel::from_code(2), None);
}

#[test]
fn bad_pool_embeddings() {
    use ErrorCode::*;
    let f = FieldId::PoolEmbeddings;
    pool_err(|r| r.pool_embeddings[7] = f32::NAN, NonFinite, f, "NaN");
    let (mut h, p) = pool_request().encode(1);
    h.n_tasks = 4;
    expect_err(
        RequestKind::Pool,
        &h,
        &p,
        &limits(),
        BadShape,
        f,
        "n_tasks is 4",
    );
    // A 2-D array where [T, S, d] is expected.
    let (mut h, p) = pool_request().encode(1);
    let i = section(&h, f);
    h.sections[i].ndim = 2;
    h.sections[i].shape = [(T * S) as u64, D as u64, 0];
    expect_err(
        RequestKind::Pool,
        &h,
        &p,
        &limits(),
        BadShape,
        f,
        "3-D [T, S, d]",
    );
    // Limits: d and T·S.
    let (h, p) = pool_request().encode(1);
    let tight = Limits {
        max_dim: 3,
        ..Limits::default()
    };
    expect_err(
        RequestKind::Pool,
        &h,
        &p,
        &tight,
        LimitExceeded,
        f,
        "max_dim is 3",
    );
    let tight = Limits {
        max_rows: 14,
        ..Limits::default()
    };
    expect_err(
        RequestKind::Pool,
        &h,
        &p,
        &tight,
        LimitExceeded,
        f,
        "T·S = 15",
    );
    let tight = Limits {
        max_blocks: 8,
        ..Limits::default()
    };
    expect_err(
        RequestKind::Pool,
        &h,
        &p,
        &tight,
        LimitExceeded,
        FieldId::TrajTask,
        "max_blocks is 8",
    );
}

#[test]
fn bad_trajectories() {
    use ErrorCode::*;
    let f = FieldId::PoolTraj;
    pool_err(
        |r| r.trajectories.pool_traj = vec![0, 1, 0, 2, 2],
        BadShape,
        f,
        "non-decreasing",
    );
    pool_err(
        |r| r.trajectories.pool_traj = vec![1, 1, 1, 2, 2],
        BadShape,
        f,
        "trajectory 0 has no",
    );
    pool_err(
        |r| r.trajectories.pool_traj = vec![0, 0, 2, 2, 2],
        BadShape,
        f,
        "trajectory 1 has no",
    );
    pool_err(
        |r| r.trajectories.pool_traj = vec![0, 0, 1, 1, 1],
        BadShape,
        f,
        "2..3 have no",
    );
    pool_err(
        |r| r.trajectories.pool_traj = vec![0, 0, 1, 2, 5],
        OutOfRange,
        f,
        "3 trajectories",
    );
    pool_err(
        |r| r.trajectories.pool_traj = vec![0, 1, 2],
        BadShape,
        f,
        "length 5",
    );
    let f = FieldId::TrajTask;
    pool_err(
        |r| r.trajectories.traj_task = vec![0, 1, 3],
        OutOfRange,
        f,
        "n_tasks is 3",
    );
    pool_err(
        |r| r.trajectories.traj_task.clear(),
        BadShape,
        f,
        "at least one trajectory",
    );
    let f = FieldId::TrajLoglik;
    pool_err(
        |r| r.trajectories.traj_loglik.data[4] = f32::INFINITY,
        NonFinite,
        f,
        "inf",
    );
    pool_err(
        |r| r.trajectories.traj_loglik.data[0] = f32::NAN,
        NonFinite,
        f,
        "NaN",
    );
    pool_err(
        |r| r.trajectories.traj_loglik = OwnedMatrix::new(vec![0.0; 6], 3, 2),
        BadShape,
        f,
        "[3, 3]",
    );
    let f = FieldId::TaskWeights;
    pool_err(
        |r| r.trajectories.task_weights = Some(vec![1.0, -1.0, 1.0]),
        NegativeValue,
        f,
        "≥ 0",
    );
    pool_err(
        |r| r.trajectories.task_weights = Some(vec![0.0; 3]),
        BadParameter,
        f,
        "all 0",
    );
    pool_err(
        |r| r.trajectories.task_weights = Some(vec![1.0; 2]),
        BadShape,
        f,
        "length 3",
    );
    pool_err(
        |r| r.trajectories.task_weights = Some(vec![f32::NAN; 3]),
        NonFinite,
        f,
        "NaN",
    );
}

#[test]
fn bad_pool_conditioning_counts_and_parameters() {
    use ErrorCode::*;
    let f = FieldId::Conditioning;
    pool_err(
        |r| r.conditioning = Some(OwnedMatrix::new(vec![0.0; 6], 2, 3)),
        BadShape,
        f,
        "pool_embeddings have d = 4",
    );
    pool_err(
        |r| r.conditioning.as_mut().unwrap().data[1] = f32::NAN,
        NonFinite,
        f,
        "NaN",
    );
    pool_err(
        |r| r.task_counts = Some(vec![0; 4]),
        BadShape,
        FieldId::TaskCounts,
        "length 3",
    );
    let f = FieldId::Temperature;
    pool_err(
        |r| r.pool.temperature = Some(-1.0),
        BadParameter,
        f,
        "finite and > 0",
    );
    pool_err(
        |r| r.pool.temperature = Some(f64::NAN),
        BadParameter,
        f,
        "finite and > 0",
    );
    pool_err(
        |r| r.pool.temperature = Some(f64::INFINITY),
        BadParameter,
        f,
        "finite and > 0",
    );
}

#[test]
fn missing_foreign_and_mismatched_kinds() {
    use ErrorCode::*;
    // A required array missing.
    let (mut h, p) = pool_request().encode(1);
    let i = section(&h, FieldId::TrajLoglik);
    h.sections[i].field = FieldId::Targets.code();
    expect_err(
        RequestKind::Pool,
        &h,
        &p,
        &limits(),
        BadSection,
        FieldId::Targets,
        "not a field of a pool request",
    );
    let mut r = pool_request();
    r.trajectories.task_weights = None;
    let (mut h, p) = r.encode(1);
    h.n_sections -= 1; // traj_loglik is last
    expect_err(
        RequestKind::Pool,
        &h,
        &p,
        &limits(),
        MissingField,
        FieldId::TrajLoglik,
        "required",
    );
    // A pool field in a rank request.
    let rank = RankRequest {
        conditioning: None,
        targets: OwnedMatrix::new(vec![1.0; 4], 2, 2),
        target_weights: None,
        target_tasks: None,
        candidates: OwnedMatrix::new(vec![1.0; 2], 1, 2),
        candidate_block: vec![0],
        block_task: vec![0],
        block_weight: None,
        task_counts: None,
        params: RequestParams::default(),
    };
    let (mut h, p) = rank.encode(1);
    h.sections[h.n_sections as usize - 1].field = FieldId::TrajTask.code();
    expect_err(
        RequestKind::Rank,
        &h,
        &p,
        &limits(),
        BadSection,
        FieldId::TrajTask,
        "not a field of a rank request",
    );
    // The decoder of one kind refuses another kind's header.
    let (h, p) = pool_request().encode(1);
    expect_err(
        RequestKind::Gp,
        &h,
        &p,
        &limits(),
        Unsupported,
        FieldId::Kind,
        "not a gp request",
    );
    expect_err(
        RequestKind::Rank,
        &h,
        &p,
        &limits(),
        Unsupported,
        FieldId::Kind,
        "not a rank request",
    );
}

#[test]
fn bad_gp_fields_and_parameters() {
    use ErrorCode::*;
    gp_err(
        |r| r.gp.state_lengthscale = Some(-2.0),
        BadParameter,
        FieldId::StateLengthscale,
        "finite and > 0",
    );
    gp_err(
        |r| r.gp.task_lengthscale = Some(f64::INFINITY),
        BadParameter,
        FieldId::TaskLengthscale,
        "finite and > 0",
    );
    let (mut h, p) = gp_request().encode(1);
    h.kernel = 7;
    expect_err(
        RequestKind::Gp,
        &h,
        &p,
        &limits(),
        BadParameter,
        FieldId::KernelParam,
        "rbf 0, matern52 1",
    );
    gp_err(
        |r| r.pool_states.data[3] = f32::NAN,
        NonFinite,
        FieldId::PoolStates,
        "NaN",
    );
    gp_err(
        |r| r.pool_states = OwnedMatrix::new(vec![], 0, 2),
        BadShape,
        FieldId::PoolStates,
        "at least one",
    );
    gp_err(
        |r| r.pool_states = OwnedMatrix::new(vec![], S, 0),
        BadShape,
        FieldId::PoolStates,
        "d ≥ 1",
    );
    gp_err(
        |r| r.task_features.data[0] = f32::NEG_INFINITY,
        NonFinite,
        FieldId::TaskFeatures,
        "inf",
    );
    let (mut h, p) = gp_request().encode(1);
    h.n_tasks = 2;
    expect_err(
        RequestKind::Gp,
        &h,
        &p,
        &limits(),
        BadShape,
        FieldId::TaskFeatures,
        "n_tasks is 2",
    );
    let tight = Limits {
        max_rows: 14,
        ..Limits::default()
    };
    let (h, p) = gp_request().encode(1);
    expect_err(
        RequestKind::Gp,
        &h,
        &p,
        &tight,
        LimitExceeded,
        FieldId::PoolStates,
        "T·S = 15",
    );
    // Conditioning pairs.
    let f = FieldId::ConditioningTasks;
    gp_err(
        |r| r.conditioning.as_mut().unwrap().1 = vec![0, 3],
        OutOfRange,
        f,
        "n_tasks is 3",
    );
    gp_err(
        |r| r.conditioning.as_mut().unwrap().1 = vec![0],
        BadShape,
        f,
        "length 2",
    );
    let f = FieldId::ConditioningStates;
    gp_err(
        |r| r.conditioning.as_mut().unwrap().0.data[2] = f32::NAN,
        NonFinite,
        f,
        "NaN",
    );
    gp_err(
        |r| r.conditioning = Some((OwnedMatrix::new(vec![0.0; 6], 2, 3), vec![0, 1])),
        BadShape,
        f,
        "pool_states have d = 2",
    );
    // One of the pair without the other.
    let (mut h, p) = gp_request().encode(1);
    h.n_sections -= 1; // conditioning_tasks is last
    expect_err(
        RequestKind::Gp,
        &h,
        &p,
        &limits(),
        MissingField,
        FieldId::ConditioningTasks,
        "required with conditioning_states",
    );
    let (mut h, p) = gp_request().encode(1);
    let n = h.n_sections as usize;
    h.sections[n - 2] = h.sections[n - 1];
    h.n_sections -= 1;
    expect_err(
        RequestKind::Gp,
        &h,
        &p,
        &limits(),
        MissingField,
        FieldId::ConditioningStates,
        "required with conditioning_tasks",
    );
    // A pool-only field in a GP request.
    let (mut h, p) = gp_request().encode(1);
    let i = section(&h, FieldId::PoolStates);
    h.sections[i].field = FieldId::PoolEmbeddings.code();
    expect_err(
        RequestKind::Gp,
        &h,
        &p,
        &limits(),
        BadSection,
        FieldId::PoolEmbeddings,
        "not a field of a gp request",
    );
}

fn outcome() -> RankOutcome {
    RankOutcome {
        ranking: vec![
            RankedTask {
                task: 1,
                score: 0.5,
            },
            RankedTask {
                task: 0,
                score: 0.25,
            },
        ],
        picks: vec![1, 1],
        diagnostics: (0..2)
            .map(|t| TaskDiagnostics {
                task: t,
                mean_posterior_variance: 0.3,
                effective_sample_size: 1.5 + f64::from(t),
                n_targets: 4,
            })
            .collect(),
        mode: ComputeMode::Exact,
        sampling: None,
        timings: Timings::default(),
        device: Default::default(),
    }
}

#[test]
fn answers_carry_the_kernel_report_and_plain_outcomes_do_not() {
    let answer = Answer {
        outcome: outcome(),
        kernel_residual: Some(3.5e-11),
        feature_rank: Some(17),
    };
    let (h, p) = encode_answer(5, &answer);
    let got = decode_answer(&h, bytemuck::cast_slice(&p)).unwrap();
    assert_eq!(got, answer);
    assert_eq!(
        decode_response(&h, bytemuck::cast_slice(&p)).unwrap(),
        answer.outcome
    );
    let (h, p) = encode_outcome(5, &answer.outcome);
    let got = decode_answer(&h, bytemuck::cast_slice(&p)).unwrap();
    assert_eq!((got.kernel_residual, got.feature_rank), (None, None));
    // The offline JSON: the outcome's keys plus the report, absent when None.
    let json = serde_json::to_value(&answer).unwrap();
    assert_eq!(json["feature_rank"], 17);
    assert_eq!(json["kernel_residual"], 3.5e-11);
    assert!(json["ranking"].is_array());
    let plain = serde_json::to_value(Answer::from(outcome())).unwrap();
    assert!(plain.get("feature_rank").is_none() && plain.get("kernel_residual").is_none());
}
