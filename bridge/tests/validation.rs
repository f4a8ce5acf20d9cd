//! Every class of malformed request is refused with the right code and a message naming the
//! field; a well-formed one yields views equal to what was sent.

use amf_bridge::decode::decode_request;
use amf_bridge::error::WireError;
use amf_bridge::limits::{Limits, ParamDefaults};
use amf_bridge::request::{OwnedMatrix, RankRequest, RequestParams};
use amf_bridge::wire::{DType, ErrorCode, FieldId, RequestHeader};

fn small_request() -> RankRequest {
    let d = 3;
    RankRequest {
        conditioning: Some(OwnedMatrix::new(vec![0.5; 2 * d], 2, d)),
        targets: OwnedMatrix::new((0..4 * d).map(|i| i as f32 * 0.1).collect(), 4, d),
        target_weights: Some(vec![1.0, 2.0, 0.0, 1.0]),
        target_tasks: Some(vec![0, 0, 1, 2]),
        candidates: OwnedMatrix::new((0..5 * d).map(|i| (i % 7) as f32).collect(), 5, d),
        candidate_block: vec![0, 0, 1, 2, 2],
        block_task: vec![0, 1, 2],
        block_weight: Some(vec![1.0, 0.5, 2.0]),
        task_counts: Some(vec![3, 0, 1]),
        params: RequestParams::default(),
    }
}

fn decode(header: &RequestHeader, payload: &[u64]) -> Result<(), WireError> {
    decode_request(
        header,
        bytemuck::cast_slice(payload),
        &Limits::default(),
        &ParamDefaults::default(),
    )
    .map(|_| ())
}

fn expect(header: &RequestHeader, payload: &[u64], code: ErrorCode, field: FieldId) {
    let err = decode(header, payload).expect_err("malformed request accepted");
    assert_eq!(
        (err.code, err.field),
        (code, field),
        "unexpected error: {err}"
    );
    assert!(
        err.message.contains(field.name()) || field == FieldId::Header || field == FieldId::Payload,
        "message does not name {}: {}",
        field.name(),
        err.message
    );
}

fn section_index(header: &RequestHeader, field: FieldId) -> usize {
    header.sections[..header.n_sections as usize]
        .iter()
        .position(|s| s.field == field.code())
        .unwrap()
}

#[test]
fn well_formed_request_decodes_to_identical_views() {
    let request = small_request();
    let (header, payload) = request.encode(7);
    let view = decode_request(
        &header,
        bytemuck::cast_slice(&payload),
        &Limits::default(),
        &ParamDefaults::default(),
    )
    .unwrap();
    assert_eq!(view.targets.data, &request.targets.data[..]);
    let squares: f64 = request
        .targets
        .data
        .iter()
        .map(|&x| f64::from(x).powi(2))
        .sum();
    let carried = view
        .targets_sum_squares
        .expect("validation sums the targets' squares");
    assert!(
        (carried - squares).abs() <= 1e-12 * squares,
        "{carried} vs {squares}"
    );
    assert_eq!(view.candidates.rows, 5);
    assert_eq!(view.conditioning.rows, 2);
    assert_eq!(view.candidate_block, &request.candidate_block[..]);
    assert_eq!(view.block_weight.unwrap(), &[1.0, 0.5, 2.0]);
    assert_eq!(view.params.noise_var, 0.1, "0 selects the default");
    assert_eq!(view.params.n_tasks, 3);
}

#[test]
fn envelope_errors() {
    let (header, payload) = small_request().encode(1);
    let mut h = header;
    h.magic = 0xdead_beef;
    expect(&h, &payload, ErrorCode::BadMagic, FieldId::Header);
    let mut h = header;
    h.protocol_version = 99;
    expect(&h, &payload, ErrorCode::VersionMismatch, FieldId::Header);
    let mut h = header;
    h.kind = 42;
    expect(&h, &payload, ErrorCode::Unsupported, FieldId::Kind);
    let mut h = header;
    h.payload_bytes = payload.len() as u64 * 8 + 64;
    expect(&h, &payload, ErrorCode::BadSection, FieldId::Payload);
    let mut h = header;
    h.n_sections = 17;
    expect(&h, &payload, ErrorCode::BadSection, FieldId::Header);
}

#[test]
fn oversized_request_names_the_limit() {
    let (header, payload) = small_request().encode(1);
    let limits = Limits {
        max_request_bytes: 64,
        ..Limits::default()
    };
    let err = decode_request(
        &header,
        bytemuck::cast_slice(&payload),
        &limits,
        &ParamDefaults::default(),
    )
    .unwrap_err();
    assert_eq!(err.code, ErrorCode::LimitExceeded);
    assert!(
        err.message.contains("max_request_bytes is 64"),
        "{}",
        err.message
    );
}

#[test]
fn section_table_errors() {
    let (header, payload) = small_request().encode(1);
    let t = section_index(&header, FieldId::Targets);
    let c = section_index(&header, FieldId::Candidates);

    let mut h = header;
    h.sections[t].offset += 4;
    expect(&h, &payload, ErrorCode::BadSection, FieldId::Targets);
    let mut h = header;
    h.sections[t].nbytes += 4;
    expect(&h, &payload, ErrorCode::BadSection, FieldId::Targets);
    let mut h = header;
    h.sections[c].offset = h.sections[t].offset;
    expect(&h, &payload, ErrorCode::BadSection, FieldId::Candidates);
    let mut h = header;
    h.sections[c].field = FieldId::Targets.code();
    expect(&h, &payload, ErrorCode::DuplicateField, FieldId::Targets);
    let mut h = header;
    h.sections[c].field = 999;
    expect(&h, &payload, ErrorCode::BadSection, FieldId::Header);
    let mut h = header;
    h.sections[t].dtype = 77;
    expect(&h, &payload, ErrorCode::BadDtype, FieldId::Targets);
    let mut h = header;
    h.sections[t].dtype = DType::U32.code();
    expect(&h, &payload, ErrorCode::BadDtype, FieldId::Targets);
    let mut h = header;
    h.sections[t].shape[2] = 5;
    expect(&h, &payload, ErrorCode::BadShape, FieldId::Targets);
    let mut h = header;
    h.sections[t].shape[0] = u64::MAX / 2;
    expect(&h, &payload, ErrorCode::BadShape, FieldId::Targets);
    // Truncated: the header claims fewer bytes than the last section needs.
    let mut h = header;
    h.payload_bytes -= 8;
    let last = (0..h.n_sections as usize)
        .max_by_key(|&i| h.sections[i].offset)
        .unwrap();
    expect(
        &h,
        &payload,
        ErrorCode::BadSection,
        FieldId::from_code(h.sections[last].field).unwrap(),
    );
    // A response field in a request.
    let mut h = header;
    h.sections[c].field = FieldId::Picks.code();
    expect(&h, &payload, ErrorCode::BadSection, FieldId::Header);
}

#[test]
fn missing_fields() {
    for field in [
        FieldId::Targets,
        FieldId::Candidates,
        FieldId::CandidateBlock,
        FieldId::BlockTask,
    ] {
        let (mut h, payload) = small_request().encode(1);
        let i = section_index(&h, field);
        h.sections[i] = h.sections[h.n_sections as usize - 1];
        h.n_sections -= 1;
        expect(&h, &payload, ErrorCode::MissingField, field);
    }
}

#[test]
fn shape_errors() {
    let mut r = small_request();
    r.conditioning = Some(OwnedMatrix::new(vec![0.0; 4], 2, 2));
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::BadShape, FieldId::Conditioning);

    let mut r = small_request();
    r.target_weights = Some(vec![1.0; 3]);
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::BadShape, FieldId::TargetWeights);

    let mut r = small_request();
    r.targets = OwnedMatrix::new(vec![], 0, 3);
    r.target_weights = None;
    r.target_tasks = None;
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::BadShape, FieldId::Targets);

    let mut r = small_request();
    r.candidate_block = vec![0, 0, 1, 2];
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::BadShape, FieldId::CandidateBlock);

    let mut r = small_request();
    r.task_counts = Some(vec![1, 2]);
    r.params.n_tasks = Some(3);
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::BadShape, FieldId::TaskCounts);

    let mut r = small_request();
    r.targets = OwnedMatrix::new(vec![], 4, 0);
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::BadShape, FieldId::Targets);
}

#[test]
fn non_finite_values_in_every_float_array() {
    for field in [
        FieldId::Conditioning,
        FieldId::Targets,
        FieldId::Candidates,
        FieldId::TargetWeights,
        FieldId::BlockWeight,
    ] {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut r = small_request();
            match field {
                FieldId::Conditioning => r.conditioning.as_mut().unwrap().data[5] = bad,
                FieldId::Targets => r.targets.data[7] = bad,
                FieldId::Candidates => r.candidates.data[14] = bad,
                FieldId::TargetWeights => r.target_weights.as_mut().unwrap()[3] = bad,
                FieldId::BlockWeight => r.block_weight.as_mut().unwrap()[0] = bad,
                _ => unreachable!(),
            }
            let (h, p) = r.encode(1);
            expect(&h, &p, ErrorCode::NonFinite, field);
        }
    }
}

/// The finite check of a large array split over threads names the same first non-finite entry
/// as one thread: NaN and ±∞ in different parts, at the parts' edges and in the last entry.
#[test]
fn a_large_array_checked_on_several_threads_names_the_first_non_finite_entry() {
    let (rows, d) = (4096, 1100); // 4.5 Mi entries: above the threshold for a parallel check
    let clean: Vec<f32> = (0..rows * d).map(|i| (i % 13) as f32 - 6.0).collect();
    let cases: [&[(usize, f32)]; 4] = [
        &[(rows * d - 1, f32::NEG_INFINITY)],
        &[(3 * rows * d / 4, f32::NAN), (rows * d / 3, f32::INFINITY)],
        &[
            (1 << 20, f32::NAN),
            ((1 << 20) + 1, f32::NAN),
            (0, f32::INFINITY),
        ],
        &[(rows * d / 2, f32::NAN), (rows * d / 2 - 1, f32::NAN)],
    ];
    for threads in [1, 2, 3, 16] {
        amf_bridge::decode::set_check_threads(threads);
        for bad in cases {
            let mut r = small_request();
            r.targets = OwnedMatrix::new(clean.clone(), rows, d);
            r.candidates = OwnedMatrix::new(vec![0.5; 5 * d], 5, d);
            (r.conditioning, r.target_weights, r.target_tasks) = (None, None, None);
            for &(i, v) in bad {
                r.targets.data[i] = v;
            }
            let first = bad.iter().map(|&(i, _)| i).min().unwrap();
            let (h, p) = r.encode(1);
            let err = decode(&h, &p).expect_err("non-finite targets accepted");
            assert_eq!(
                (err.code, err.field),
                (ErrorCode::NonFinite, FieldId::Targets)
            );
            assert!(
                err.message.ends_with(&format!("at flat index {first}")),
                "{threads} threads: {}",
                err.message
            );
        }
        let mut r = small_request();
        r.targets = OwnedMatrix::new(clean.clone(), rows, d);
        r.candidates = OwnedMatrix::new(vec![0.5; 5 * d], 5, d);
        (r.conditioning, r.target_weights, r.target_tasks) = (None, None, None);
        let (h, p) = r.encode(1);
        let view = decode_request(
            &h,
            bytemuck::cast_slice(&p),
            &Limits::default(),
            &ParamDefaults::default(),
        )
        .unwrap_or_else(|e| panic!("{threads} threads: a clean request refused: {e}"));
        // The check is the targets' sum of squares, which the engine then uses for κ.
        assert_eq!(
            view.targets_sum_squares.map(f64::to_bits),
            Some(amf_bridge::finite::sum_of_squares(&clean, 1).to_bits()),
            "{threads} threads"
        );
    }
    amf_bridge::decode::set_check_threads(1);
}

#[test]
fn negative_weights_and_ids_out_of_range() {
    let mut r = small_request();
    r.target_weights.as_mut().unwrap()[1] = -1.0;
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::NegativeValue, FieldId::TargetWeights);

    let mut r = small_request();
    r.block_weight.as_mut().unwrap()[2] = -0.5;
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::NegativeValue, FieldId::BlockWeight);

    let mut r = small_request();
    r.block_task[1] = 3;
    r.params.n_tasks = Some(3);
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::OutOfRange, FieldId::BlockTask);

    let mut r = small_request();
    r.target_tasks.as_mut().unwrap()[0] = 9;
    r.params.n_tasks = Some(3);
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::OutOfRange, FieldId::TargetTasks);

    let mut r = small_request();
    r.candidate_block = vec![0, 0, 1, 3, 3];
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::OutOfRange, FieldId::CandidateBlock);

    let mut r = small_request();
    r.candidate_block = vec![0, 1, 0, 2, 2];
    let (h, p) = r.encode(1);
    expect(&h, &p, ErrorCode::BadShape, FieldId::CandidateBlock);
}

#[test]
fn parameter_errors() {
    let (header, payload) = small_request().encode(1);
    type Case = (fn(&mut RequestHeader), ErrorCode, FieldId);
    let cases: [Case; 7] = [
        (
            |h| h.objective = 9,
            ErrorCode::BadParameter,
            FieldId::ObjectiveParam,
        ),
        (
            |h| h.noise_var = -1.0,
            ErrorCode::BadParameter,
            FieldId::NoiseVar,
        ),
        (
            |h| h.noise_var = f64::NAN,
            ErrorCode::BadParameter,
            FieldId::NoiseVar,
        ),
        (
            |h| h.prior_var = f64::INFINITY,
            ErrorCode::BadParameter,
            FieldId::PriorVar,
        ),
        (
            |h| h.normalize = 2,
            ErrorCode::BadParameter,
            FieldId::Normalize,
        ),
        (
            |h| h.batch_size = 1_000_000,
            ErrorCode::LimitExceeded,
            FieldId::BatchSize,
        ),
        (|h| h.n_tasks = 0, ErrorCode::BadParameter, FieldId::NTasks),
    ];
    for (mutate, code, field) in cases {
        let mut h = header;
        mutate(&mut h);
        expect(&h, &payload, code, field);
    }
}

#[test]
fn dimension_limits() {
    let (header, payload) = small_request().encode(1);
    let limits = Limits {
        max_dim: 2,
        ..Limits::default()
    };
    let err = decode_request(
        &header,
        bytemuck::cast_slice(&payload),
        &limits,
        &ParamDefaults::default(),
    )
    .unwrap_err();
    assert_eq!(
        (err.code, err.field),
        (ErrorCode::LimitExceeded, FieldId::Targets)
    );
    assert!(err.message.contains("max_dim is 2"));
    let limits = Limits {
        max_rows: 3,
        ..Limits::default()
    };
    let err = decode_request(
        &header,
        bytemuck::cast_slice(&payload),
        &limits,
        &ParamDefaults::default(),
    )
    .unwrap_err();
    assert_eq!(
        (err.code, err.field),
        (ErrorCode::LimitExceeded, FieldId::Targets)
    );
}
