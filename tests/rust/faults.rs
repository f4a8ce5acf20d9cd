//! Faults on real processes: SIGKILLed clients (holding a loan, or with a request in flight), a
//! SIGKILLed selector with requests in flight and its restart, a too small `/dev/shm`, and
//! requests over the configured maximum.
//!
//! Each scenario runs in a private mount namespace with its own `/dev/shm` and `/tmp/iceoryx2`
//! (see `support`), so that nothing but the selector under test removes a dead node and every
//! iceoryx2 file present belongs to the scenario. Measured figures are printed and merged into
//! `benches/results/reliability.json` (section `faults`).

mod support;

use std::path::Path;
use std::time::{Duration, Instant};

use amf_bridge::client::{Client, ClientError, ClientOptions};
use amf_bridge::transport::{ClientPorts, Ipc, OpenError};
use amf_bridge::view::Objective;
use amf_bridge::wire::{ErrorCode, FieldId};
use iceoryx2::prelude::*;
use nix::sys::signal::Signal;
use serde_json::json;
use support::*;

const SIGBUS: i32 = 7;

#[test]
fn child_role_entry_point() {
    run_role_if_requested(&[
        ("loan-holder", role_loan_holder),
        ("in-flight", role_in_flight),
        ("rogue-writer", role_rogue_writer),
    ]);
}

fn env(name: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| panic!("{name} is not set"))
}

/// Opens the instance's ports, loans `AMF_LOAN_BYTES`, writes every byte and holds the loan.
fn role_loan_holder() {
    let node = NodeBuilder::new().create::<Ipc>().unwrap();
    let bytes: usize = env("AMF_LOAN_BYTES").parse().unwrap();
    let ports = ClientPorts::open(&node, &env("AMF_INSTANCE"), bytes / 8).unwrap();
    println!("{TAG}node={}", node.id().value());
    let loan = ports.client.loan_slice_uninit(bytes / 8).unwrap();
    let _held = loan.write_from_fn(|i| i as u64);
    println!("{TAG}holding");
    loop {
        std::thread::sleep(Duration::from_secs(60));
    }
}

/// Sends one request with seed `AMF_SEED` (the selector delays it) and waits for the answer.
fn role_in_flight() {
    let mut client = Client::connect(&env("AMF_INSTANCE"), options()).unwrap();
    println!("{TAG}node={}", client.node().id().value());
    let seed: u64 = env("AMF_SEED").parse().unwrap();
    let request = request(seed, 64, 16, Objective::Amf);
    println!("{TAG}sending");
    let result = client.rank(&request);
    println!("{TAG}answered {}", result.is_ok());
    loop {
        std::thread::sleep(Duration::from_secs(60));
    }
}

/// Loans `AMF_LOAN_BYTES` and writes all of it without checking the free space first: dies by
/// SIGBUS when `/dev/shm` cannot back the loan.
fn role_rogue_writer() {
    let node = NodeBuilder::new().create::<Ipc>().unwrap();
    let bytes: usize = env("AMF_LOAN_BYTES").parse().unwrap();
    let ports = ClientPorts::open(&node, &env("AMF_INSTANCE"), bytes / 8).unwrap();
    println!("{TAG}node={}", node.id().value());
    let loan = ports.client.loan_slice_uninit(bytes / 8).unwrap();
    println!("{TAG}writing");
    let _written = loan.write_from_fn(|i| i as u64);
    println!("{TAG}survived");
}

/// Grows `path` until the filesystem has at most `leave` bytes free; returns the free bytes.
fn fill(path: &Path, leave: u64) -> u64 {
    use std::io::Write;
    let free = || {
        let s = nix::sys::statvfs::statvfs(path.parent().unwrap()).unwrap();
        s.blocks_available() as u64 * s.fragment_size() as u64
    };
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .unwrap();
    let chunk = vec![0x5a_u8; 1 << 20];
    while free() > leave {
        let n = (free() - leave).clamp(4096, 1 << 20) as usize;
        if file.write_all(&chunk[..n]).is_err() {
            break; // ENOSPC: full
        }
    }
    file.sync_all().ok();
    free()
}

fn ms(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e4).round() / 10.0
}

/// Node id printed by a child.
fn child_node(child: &Proc) -> u128 {
    child
        .expect_line(&format!("{TAG}node="), Duration::from_secs(20))
        .parse()
        .unwrap()
}

/// Counts of a node's entries under `/dev/shm` and `/tmp/iceoryx2`.
fn split_counts(resources: &[std::path::PathBuf]) -> (usize, usize) {
    let shm = resources.iter().filter(|p| p.starts_with(SHM)).count();
    (shm, resources.len() - shm)
}

/// SIGKILLs `child` and measures how long the selector takes to remove every resource of the
/// child's node. Returns (ms, shm entries before, iceoryx2 entries before).
fn kill_and_time_cleanup(mut child: Proc, node: u128, bound: Duration) -> (f64, usize, usize) {
    let ports = port_ids(node);
    assert!(!ports.is_empty(), "node {node} registered no ports");
    let before = node_resources(node, &ports);
    let (shm, iox) = split_counts(&before);
    assert!(
        shm > 0 && iox > 0,
        "nothing attributable to node {node}: {before:?}"
    );
    assert_eq!(node_state(node), Some("alive"));
    child.signal(Signal::SIGKILL);
    let killed = Instant::now();
    child.wait_exit(Duration::from_secs(10)).expect("SIGKILL");
    assert_eq!(
        node_state(node),
        Some("dead"),
        "a killed node lists as dead"
    );
    let took = time_until(bound, || {
        node_resources(node, &ports).is_empty() && node_state(node).is_none()
    });
    let left = node_resources(node, &ports);
    assert!(
        took.is_some(),
        "{} resources of the dead node {node} still there after {bound:?}: {left:?}",
        left.len()
    );
    (
        ms(killed
            .elapsed()
            .min(took.unwrap() + Duration::from_millis(5))),
        shm,
        iox,
    )
}

#[test]
fn sigkilled_client_holding_a_loan_is_cleaned_up_and_its_slot_reused() {
    isolated(
        "sigkilled_client_holding_a_loan_is_cleaned_up_and_its_slot_reused",
        Isolation::default(),
        scenario_loan_holder,
    );
}

fn scenario_loan_holder() {
    // Two client slots: this test's client and one loan holder at a time. A leaked slot would
    // make the next loan holder fail to connect.
    let interval_ms = 1000;
    let config =
        format!("[service]\ncleanup_interval_ms = {interval_ms}\n[service.qos]\nmax_clients = 2\n");
    let selector = Selector::start(&unique("loanholder"), Some(&config), &[]);
    let mut client = Client::connect(&selector.instance, options()).unwrap();
    let bound = Duration::from_millis(interval_ms) + Duration::from_secs(3);
    let mut rounds = Vec::new();
    for round in 0..3 {
        let child = spawn_role(
            "loan-holder",
            &[
                ("AMF_INSTANCE", selector.instance.clone()),
                ("AMF_LOAN_BYTES", (8usize << 20).to_string()),
            ],
            selector.dir.join(format!("holder{round}.log")),
        );
        let node = child_node(&child);
        child.expect_line(&format!("{TAG}holding"), Duration::from_secs(20));
        let (took, shm, iox) = kill_and_time_cleanup(child, node, bound);
        println!(
            "FIGURE loan-holder round {round}: {shm} /dev/shm + {iox} /tmp/iceoryx2 entries removed {took} ms after SIGKILL (cleanup_interval_ms = {interval_ms})"
        );
        rounds.push(json!({"cleanup_ms": took, "shm_entries": shm, "iceoryx2_entries": iox}));
        let r = request(round, 50, 8, Objective::Amf);
        client.rank(&r).expect("the selector keeps serving");
    }
    let mut selector = selector;
    assert!(selector.proc.is_running());
    assert!(selector
        .proc
        .stderr()
        .contains("removed the resources of dead nodes"));
    record_figures(
        "faults_sigkill_client_holding_loan",
        json!({"cleanup_interval_ms": interval_ms, "loan_bytes": 8 << 20, "rounds": rounds}),
    );
}

#[test]
fn sigkilled_client_with_a_request_in_flight_is_cleaned_up() {
    isolated(
        "sigkilled_client_with_a_request_in_flight_is_cleaned_up",
        Isolation::default(),
        scenario_in_flight,
    );
}

fn scenario_in_flight() {
    let interval_ms = 1000;
    let delay_ms = 1000;
    let config = format!("[service]\ncleanup_interval_ms = {interval_ms}\n");
    let selector = Selector::start(
        &unique("inflight"),
        Some(&config),
        &["--fault-injection", &format!("delay-on-seed=77:{delay_ms}")],
    );
    let child = spawn_role(
        "in-flight",
        &[
            ("AMF_INSTANCE", selector.instance.clone()),
            ("AMF_SEED", "77".into()),
        ],
        selector.dir.join("inflight.log"),
    );
    let node = child_node(&child);
    child.expect_line(&format!("{TAG}sending"), Duration::from_secs(20));
    std::thread::sleep(Duration::from_millis(100));
    let bound = Duration::from_millis(interval_ms + delay_ms) + Duration::from_secs(3);
    let (took, shm, iox) = kill_and_time_cleanup(child, node, bound);
    println!(
        "FIGURE in-flight: {shm} /dev/shm + {iox} /tmp/iceoryx2 entries removed {took} ms after SIGKILL (the request was still being handled for ~{} ms; cleanup_interval_ms = {interval_ms})",
        delay_ms - 100
    );
    let mut client = Client::connect(&selector.instance, options()).unwrap();
    for seed in [1, 77] {
        let r = request(seed, 50, 8, Objective::Vtl);
        client.rank(&r).expect("the selector keeps serving");
    }
    let mut selector = selector;
    assert!(selector.proc.is_running());
    record_figures(
        "faults_sigkill_client_in_flight",
        json!({"cleanup_interval_ms": interval_ms, "handler_delay_ms": delay_ms, "cleanup_ms": took, "shm_entries": shm, "iceoryx2_entries": iox}),
    );
}

#[test]
fn sigkilled_selector_gives_a_clear_error_and_clients_reconnect_after_a_restart() {
    isolated(
        "sigkilled_selector_gives_a_clear_error_and_clients_reconnect_after_a_restart",
        Isolation::default(),
        scenario_selector_killed,
    );
}

fn scenario_selector_killed() {
    let instance = unique("selkill");
    let mut first = Selector::start(
        &instance,
        None,
        &["--fault-injection", "delay-on-seed=88:5000"],
    );
    let first_node_dirs = std::fs::read_dir(Path::new(IOX_ROOT).join("nodes"))
        .unwrap()
        .count();
    assert!(first_node_dirs > 0);
    let short = ClientOptions {
        connect_timeout: Duration::from_secs(1),
        ..options()
    };
    // Two clients (each in its own thread: a client is not Send), each with a request in flight
    // when the selector dies; after the restart each sends again on the same client.
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let (gone_tx, gone_rx) = std::sync::mpsc::channel();
    let recv_gone = |rx: &std::sync::mpsc::Receiver<_>| {
        rx.recv_timeout(Duration::from_secs(20))
            .expect("a client thread failed or hung")
    };
    let mut go = Vec::new();
    let workers: Vec<_> = (0..2u64)
        .map(|i| {
            let instance = instance.clone();
            let (ready_tx, gone_tx) = (ready_tx.clone(), gone_tx.clone());
            let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
            go.push(go_tx);
            std::thread::spawn(move || {
                let mut client = Client::connect(&instance, short).unwrap();
                client.rank(&request(i, 50, 8, Objective::Amf)).unwrap();
                ready_tx.send(()).unwrap();
                go_rx.recv().unwrap();
                let err = client
                    .rank(&request(88, 50, 8, Objective::Amf))
                    .expect_err("answered by a dead selector");
                gone_tx
                    .send((
                        err.to_string(),
                        matches!(err, ClientError::SelectorGone { .. }),
                        Instant::now(),
                    ))
                    .unwrap();
                // Without a selector: a clear error after connect_timeout, not a hang.
                go_rx.recv().unwrap();
                let started = Instant::now();
                let err = client
                    .rank(&request(3, 50, 8, Objective::Amf))
                    .expect_err("no selector is running");
                assert!(
                    matches!(err, ClientError::Open(OpenError::NotRunning { .. })),
                    "{err:?}"
                );
                assert!(
                    err.to_string().contains("amf-selector serve --instance"),
                    "{err}"
                );
                let not_running = started.elapsed();
                ready_tx.send(()).unwrap();
                // After the restart: the same client carries on.
                go_rx.recv().unwrap();
                client
                    .rank(&request(10 + i, 50, 8, Objective::Amf))
                    .expect("the next call reconnects");
                (client.reconnects(), not_running)
            })
        })
        .collect();
    ready_rx.recv().unwrap();
    ready_rx.recv().unwrap();
    for g in &go {
        g.send(()).unwrap();
    }
    std::thread::sleep(Duration::from_millis(300));
    first.proc.signal(Signal::SIGKILL);
    let killed = Instant::now();
    first.proc.wait_exit(Duration::from_secs(10)).unwrap();
    let mut detect_ms = Vec::new();
    for _ in 0..2 {
        let (text, gone, at): (String, bool, Instant) = recv_gone(&gone_rx);
        let took = at.duration_since(killed);
        assert!(gone, "expected SelectorGone, got {text}");
        assert!(
            text.contains("went away") && text.contains("reconnects"),
            "{text}"
        );
        assert!(took < Duration::from_secs(3), "noticed only after {took:?}");
        detect_ms.push(ms(took));
    }
    println!("FIGURE selector SIGKILL: clients with a request in flight got SelectorGone after {detect_ms:?} ms");
    for g in &go {
        g.send(()).unwrap();
    }
    ready_rx.recv().unwrap();
    ready_rx.recv().unwrap();

    // Restart: the same clients carry on without being recreated.
    let second = Selector::start(&instance, None, &[]);
    let restarted = Instant::now();
    for g in &go {
        g.send(()).unwrap();
    }
    let mut not_running_ms = Vec::new();
    for worker in workers {
        let (reconnects, not_running) = worker.join().unwrap();
        assert_eq!(reconnects, 1);
        not_running_ms.push(ms(not_running));
    }
    let reconnect_ms = ms(restarted.elapsed());
    println!("FIGURE selector restart: NotRunning after {not_running_ms:?} ms without a selector (connect_timeout 1 s); both old clients answered {reconnect_ms} ms after the restart (transparent reconnect)");

    // Nothing stale: after a clean stop every entry is gone but iceoryx2's global node counter.
    let mut second = second;
    second.proc.signal(Signal::SIGTERM);
    assert!(second
        .proc
        .wait_exit(Duration::from_secs(10))
        .unwrap()
        .success());
    let mut left: Vec<_> = walk(Path::new(SHM));
    left.extend(walk(Path::new(IOX_ROOT)));
    left.retain(|p| !p.to_string_lossy().ends_with(".global_mgmt"));
    left.retain(|p| !(p.is_dir() && std::fs::read_dir(p).is_ok_and(|mut d| d.next().is_none())));
    assert!(
        left.is_empty(),
        "stale entries after the restart and stop: {left:?}"
    );
    let mut nodes = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |_| {
        nodes += 1;
        CallbackProgression::Continue
    });
    assert_eq!(nodes, 0, "nodes listed after everything stopped");
    record_figures(
        "faults_sigkill_selector",
        json!({"selector_gone_detected_ms": detect_ms, "not_running_error_ms": not_running_ms, "connect_timeout_ms": 1000, "reconnect_after_restart_ms": reconnect_ms, "stale_entries_after_stop": 0}),
    );
}

#[test]
fn a_too_small_dev_shm_is_refused_at_start_and_at_loan_time_and_never_sigbuses_the_selector() {
    isolated(
        "a_too_small_dev_shm_is_refused_at_start_and_at_loan_time_and_never_sigbuses_the_selector",
        Isolation {
            shm_mib: 64,
            ..Isolation::default()
        },
        scenario_small_shm,
    );
}

fn scenario_small_shm() {
    // The default maximum (1 GiB) cannot fit a 64 MiB /dev/shm: refused at start-up.
    let started = Instant::now();
    let mut refused = Selector::spawn(&unique("bigmax"), None, &[]);
    let status = refused
        .proc
        .wait_exit(Duration::from_secs(20))
        .expect("selector started on a too small /dev/shm");
    assert!(!status.success());
    let stderr = refused.proc.stderr();
    assert!(
        stderr.contains("/dev/shm has 64 MiB free")
            && stderr.contains("max_request_bytes")
            && stderr.contains("--shm-size"),
        "{stderr}"
    );
    let refused_ms = ms(started.elapsed());

    let max = 16usize << 20;
    let config = format!("[limits]\nmax_request_bytes = {max}\n");
    let selector = Selector::start(&unique("smallshm"), Some(&config), &[]);
    let mut client = Client::connect(&selector.instance, options()).unwrap();
    client.rank(&request(1, 50, 8, Objective::Amf)).unwrap();

    // Larger than the configured maximum but it fits /dev/shm: refused naming the limit.
    let over = request(2, 30_000, 160, Objective::Amf);
    match client.rank(&over) {
        Err(ClientError::Rejected(e)) => {
            assert_eq!(
                (e.code, e.field),
                (ErrorCode::LimitExceeded, FieldId::Payload)
            );
            assert!(
                e.message.contains(&format!("max_request_bytes is {max}")),
                "{}",
                e.message
            );
        }
        other => panic!("expected limit_exceeded, got {:?}", other.map(|_| ())),
    }
    // Larger than /dev/shm can hold: the client refuses before writing (no SIGBUS).
    let huge = request(3, 100_000, 256, Objective::Amf);
    match client.rank(&huge) {
        Err(e @ ClientError::ShmFull { .. }) => {
            assert!(e.to_string().contains("/dev/shm has"), "{e}");
        }
        other => panic!("expected ShmFull, got {:?}", other.map(|_| ())),
    }
    client.rank(&request(4, 50, 8, Objective::Amf)).unwrap();

    // A client that writes a loan /dev/shm cannot back dies by SIGBUS; the selector does not,
    // also while /dev/shm is full.
    let mut rogue = spawn_role(
        "rogue-writer",
        &[
            ("AMF_INSTANCE", selector.instance.clone()),
            ("AMF_LOAN_BYTES", (96usize << 20).to_string()),
        ],
        selector.dir.join("rogue.log"),
    );
    let rogue_node = child_node(&rogue);
    rogue.expect_line(&format!("{TAG}writing"), Duration::from_secs(20));
    let status = rogue
        .wait_exit(Duration::from_secs(20))
        .expect("rogue hung");
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(status.signal(), Some(SIGBUS), "rogue writer: {status:?}");
    let mut selector = selector;
    assert!(
        selector.proc.is_running(),
        "the selector died: {}",
        selector.proc.stderr()
    );
    // The selector removes the rogue's segment; then /dev/shm has room again.
    let cleaned = time_until(Duration::from_secs(5), || node_state(rogue_node).is_none());
    assert!(cleaned.is_some(), "the rogue's node was not cleaned up");
    let small = |seed| request(seed, 50, 8, Objective::Amf);
    for seed in 10..20 {
        client.rank(&small(seed)).unwrap(); // also warms this client's request pages
    }

    // /dev/shm nearly full (128 KiB left): small answers still fit; an answer larger than any
    // before (20,000 tasks: ~400 KB of diagnostics) is refused with an error naming /dev/shm.
    let filler = Path::new(SHM).join("filler");
    let left = fill(&filler, 128 << 10);
    for seed in 20..25 {
        client.rank(&small(seed)).expect("a small answer fits");
    }
    let mut big = small(25);
    big.params.n_tasks = Some(20_000);
    big.task_counts = None;
    let big_error = match client.rank(&big) {
        Err(ClientError::Rejected(e)) => {
            assert_eq!(
                (e.code, e.field),
                (ErrorCode::LimitExceeded, FieldId::Payload)
            );
            assert!(e.message.contains("/dev/shm has"), "{}", e.message);
            e.message
        }
        other => panic!("expected limit_exceeded, got {:?}", other.map(|_| ())),
    };
    // /dev/shm full: the selector drops the request instead of dying by SIGBUS; the client
    // hears of it at once.
    let full = fill(&filler, 0);
    let started = Instant::now();
    let dropped = client
        .rank(&small(30))
        .expect_err("answered from a full /dev/shm");
    assert!(
        matches!(dropped, ClientError::SelectorGone { .. }),
        "{dropped:?}"
    );
    let dropped_ms = ms(started.elapsed());
    assert!(
        selector.proc.is_running(),
        "the selector died: {}",
        selector.proc.stderr()
    );
    assert!(selector
        .proc
        .stderr()
        .contains("dropping the request unanswered"));
    std::fs::remove_file(&filler).unwrap();
    client
        .rank(&small(31))
        .expect("serving again once /dev/shm has room");
    client.rank(&big).expect("the large answer fits again");
    println!(
        "FIGURE small /dev/shm: refused at start in {refused_ms} ms; rogue writer died by SIGBUS, selector alive; with {left} B free a large answer was refused ({big_error}); with {full} B free the request was dropped and the client told in {dropped_ms} ms"
    );
    record_figures(
        "faults_small_shm",
        json!({"shm_mib": 64, "refused_at_start_ms": refused_ms, "rogue_writer_signal": SIGBUS, "nearly_full_free_bytes": left, "large_answer_refused": big_error, "full_free_bytes": full, "full_request_dropped_notice_ms": dropped_ms}),
    );
}
