//! Stateful sessions on real processes: the `amf-selector serve` binary, Rust clients in this
//! process and, for client death, a client process of this test binary that is SIGKILLed.
//!
//! Agreement: a session rank must equal (to rounding) a stateless `rank` whose conditioning is
//! every row opened and appended, with the same κ. Lifecycle: owner, limits, expiry, death of
//! the owner, restart of the selector, bad input; the selector keeps serving after each.

mod support;

use std::time::{Duration, Instant};

use amf_bridge::client::{Client, ClientError};
use amf_bridge::request::{OwnedMatrix, RankRequest, SessionKappa, SessionOpenRequest};
use amf_bridge::view::Objective;
use amf_bridge::wire::{ErrorCode, FieldId};
use nix::sys::signal::Signal;
use serde_json::json;
use support::*;

#[test]
fn child_role_entry_point() {
    run_role_if_requested(&[("session-owner", role_session_owner)]);
}

/// Opens a session on `AMF_INSTANCE`, prints its id and holds it until killed.
fn role_session_owner() {
    let instance = std::env::var("AMF_INSTANCE").unwrap();
    let mut client = Client::connect(&instance, options()).unwrap();
    let req = request(1, 32, 8, Objective::Amf);
    let info = client.open_session(&open_request(&req, 6)).unwrap();
    println!("{TAG}session={}", info.session_id);
    loop {
        std::thread::sleep(Duration::from_secs(60));
    }
}

/// A `session_open` with the first `n` conditioning rows of `req` and κ from its targets.
fn open_request(req: &RankRequest, n: usize) -> SessionOpenRequest {
    let c = req.conditioning.as_ref().unwrap();
    SessionOpenRequest {
        conditioning: rows_of(c, 0, n),
        kappa: SessionKappa::Targets(req.targets.clone()),
        noise_var: req.params.noise_var,
        prior_var: req.params.prior_var,
    }
}

fn rows_of(m: &OwnedMatrix, start: usize, end: usize) -> OwnedMatrix {
    OwnedMatrix::new(
        m.data[start * m.cols..end * m.cols].to_vec(),
        end - start,
        m.cols,
    )
}

fn rejected(result: Result<impl std::fmt::Debug, ClientError>) -> amf_bridge::error::WireError {
    match result {
        Err(ClientError::Rejected(e)) => e,
        other => panic!("expected a rejection, got {other:?}"),
    }
}

fn assert_same(a: &amf_bridge::outcome::RankOutcome, b: &amf_bridge::outcome::RankOutcome) {
    assert_eq!(a.picks, b.picks);
    assert_eq!(a.ranking.len(), b.ranking.len());
    for (x, y) in a.ranking.iter().zip(&b.ranking) {
        assert_eq!(x.task, y.task);
        assert!(
            (x.score - y.score).abs() <= 1e-9 * y.score.abs().max(1e-6),
            "{} vs {}",
            x.score,
            y.score
        );
    }
    for (x, y) in a.diagnostics.iter().zip(&b.diagnostics) {
        let (u, v) = (x.mean_posterior_variance, y.mean_posterior_variance);
        assert!(u.is_nan() && v.is_nan() || (u - v).abs() <= 1e-9 * v.abs().max(1e-6));
    }
}

#[test]
fn session_rank_equals_stateless_rank_with_all_rows_and_leaves_the_session_unchanged() {
    let instance = unique("sess-agree");
    let _selector = Selector::start(&instance, None, &[]);
    let mut client = Client::connect(&instance, options()).unwrap();
    // d = 8 with 10 rows crosses from function to weight space (4·n ≥ d) during the appends;
    // d = 64 stays in function space throughout.
    for d in [8, 64] {
        for objective in Objective::ALL {
            let req = request(7 + d as u64, 40, d, objective);
            let cond = req.conditioning.clone().unwrap();
            let info = client.open_session(&open_request(&req, 1)).unwrap();
            assert_eq!(info.rows, 1);
            let id = info.session_id;
            for (a, b) in [(1, 1), (1, 4), (4, 10)] {
                let after = client.append_session(id, &rows_of(&cond, a, b)).unwrap();
                assert_eq!(after.rows as usize, b);
            }
            let stateless = client.rank(&req).unwrap();
            let first = client.rank_session(id, &req).unwrap();
            let again = client.rank_session(id, &req).unwrap();
            assert_same(&first, &stateless);
            assert_same(&again, &first);
            let closed = client.close_session(id).unwrap();
            assert_eq!(closed.rows, 10);
        }
    }
}

#[test]
fn another_client_cannot_use_a_session_and_closed_ids_are_unknown() {
    let instance = unique("sess-owner");
    let _selector = Selector::start(&instance, None, &[]);
    let mut owner = Client::connect(&instance, options()).unwrap();
    let mut other = Client::connect(&instance, options()).unwrap();
    let req = request(3, 24, 8, Objective::Amf);
    let id = owner
        .open_session(&open_request(&req, 4))
        .unwrap()
        .session_id;
    for e in [
        rejected(other.rank_session(id, &req)),
        rejected(other.append_session(id, &rows_of(req.conditioning.as_ref().unwrap(), 0, 1))),
        rejected(other.close_session(id)),
    ] {
        assert_eq!(e.code, ErrorCode::NotSessionOwner, "{e}");
        assert_eq!(e.field, FieldId::SessionId);
    }
    owner.rank_session(id, &req).unwrap();
    owner.close_session(id).unwrap();
    let e = rejected(owner.rank_session(id, &req));
    assert_eq!(e.code, ErrorCode::UnknownSession);
    assert!(e.message.contains("closed"), "{e}");
    let e = rejected(owner.rank_session(0, &req));
    assert_eq!(e.code, ErrorCode::UnknownSession);
    // Still serving.
    other.rank(&req).unwrap();
}

#[test]
fn limits_expiry_and_bad_input_are_answered_and_the_selector_keeps_serving() {
    let instance = unique("sess-limits");
    let config = "[service]\ncleanup_interval_ms = 100\n[sessions]\nmax_sessions = 2\nmax_rows = 12\nidle_expiry_s = 1.5\n";
    let _selector = Selector::start(&instance, Some(config), &[]);
    let mut client = Client::connect(&instance, options()).unwrap();
    let req = request(5, 24, 8, Objective::Vtl);
    let cond = req.conditioning.clone().unwrap();
    let a = client
        .open_session(&open_request(&req, 4))
        .unwrap()
        .session_id;
    let b = client
        .open_session(&open_request(&req, 4))
        .unwrap()
        .session_id;
    let e = rejected(client.open_session(&open_request(&req, 4)));
    assert_eq!(
        (e.code, e.field),
        (ErrorCode::LimitExceeded, FieldId::SessionId)
    );
    assert!(e.message.contains("max_sessions is 2"), "{e}");
    // 4 + 10 rows > 12.
    let ten = OwnedMatrix::new(cond.data.repeat(1), 10, 8);
    let e = rejected(client.append_session(a, &ten));
    assert_eq!(
        (e.code, e.field),
        (ErrorCode::LimitExceeded, FieldId::Conditioning)
    );
    assert!(e.message.contains("max_rows is 12"), "{e}");
    // NaN and a wrong d are refused; the session is unchanged.
    let mut nan = rows_of(&cond, 4, 6);
    nan.data[3] = f32::NAN;
    let e = rejected(client.append_session(a, &nan));
    assert_eq!(
        (e.code, e.field),
        (ErrorCode::NonFinite, FieldId::Conditioning)
    );
    let wrong = OwnedMatrix::new(vec![0.5; 2 * 9], 2, 9);
    let e = rejected(client.append_session(a, &wrong));
    assert_eq!(
        (e.code, e.field),
        (ErrorCode::BadShape, FieldId::Conditioning)
    );
    let wrong_rank = request(5, 24, 9, Objective::Vtl);
    let e = rejected(client.rank_session(a, &wrong_rank));
    assert_eq!((e.code, e.field), (ErrorCode::BadShape, FieldId::Targets));
    client.append_session(a, &rows_of(&cond, 4, 10)).unwrap();
    assert_same(
        &client.rank_session(a, &req).unwrap(),
        &client.rank(&req).unwrap(),
    );
    // Expiry: `b` is unused for longer than 1.5 s; `a` is kept alive.
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(2200) {
        client.rank_session(a, &req).unwrap();
        std::thread::sleep(Duration::from_millis(300));
    }
    let e = rejected(client.rank_session(b, &req));
    assert_eq!(e.code, ErrorCode::UnknownSession);
    assert!(e.message.contains("expired"), "{e}");
    // Its slot is free again.
    client.open_session(&open_request(&req, 2)).unwrap();
}

#[test]
fn a_session_dies_with_its_sigkilled_client_within_a_bounded_time() {
    let instance = unique("sess-death");
    let interval_ms = 200;
    let config = format!("[service]\ncleanup_interval_ms = {interval_ms}\n");
    let _selector = Selector::start(&instance, Some(&config), &[]);
    let mut observer = Client::connect(&instance, options()).unwrap();
    let dir = scratch_dir("sess-death");
    let child = spawn_role(
        "session-owner",
        &[("AMF_INSTANCE", instance.clone())],
        dir.join("child.log"),
    );
    let id: u64 = child
        .expect_line(&format!("{TAG}session="), Duration::from_secs(30))
        .trim()
        .parse()
        .unwrap();
    let req = request(1, 32, 8, Objective::Amf);
    let e = rejected(observer.rank_session(id, &req));
    assert_eq!(e.code, ErrorCode::NotSessionOwner, "{e}");
    child.signal(Signal::SIGKILL);
    let killed = Instant::now();
    let mut last = String::new();
    let took = time_until(Duration::from_secs(10), || {
        let e = rejected(observer.rank_session(id, &req));
        last = e.to_string();
        e.code == ErrorCode::UnknownSession
    })
    .unwrap_or_else(|| panic!("the session outlived its client by 10 s: {last}"));
    assert!(last.contains("owner's client went away"), "{last}");
    let ms = killed.elapsed().as_secs_f64() * 1e3;
    eprintln!("session of a SIGKILLed client dropped after {ms:.0} ms (cleanup interval {interval_ms} ms)");
    // One clean-up tick removes the dead node and drops its sessions; allow a second tick
    // and scheduling noise on 2 shared cores.
    assert!(
        took <= Duration::from_millis(3 * interval_ms + 300),
        "{ms} ms"
    );
    record_figures(
        "session_client_death",
        json!({"cleanup_interval_ms": interval_ms, "dropped_after_ms": ms}),
    );
    drop(child);
}

#[test]
fn sessions_do_not_survive_a_selector_restart_and_the_error_says_so() {
    let instance = unique("sess-restart");
    let selector = Selector::start(&instance, None, &[]);
    let mut client = Client::connect(&instance, options()).unwrap();
    let req = request(9, 24, 8, Objective::Amf);
    let id = client
        .open_session(&open_request(&req, 4))
        .unwrap()
        .session_id;
    drop(selector);
    let _again = Selector::start(&instance, None, &[]);
    // The first call notices the outage (one error), the next reconnects.
    let mut outcome = client.rank_session(id, &req);
    if matches!(outcome, Err(ClientError::SelectorGone { .. })) {
        outcome = client.rank_session(id, &req);
    }
    let e = rejected(outcome);
    assert_eq!(e.code, ErrorCode::UnknownSession);
    assert!(e.message.contains("may have restarted"), "{e}");
    client.rank(&req).unwrap();
}
