//! Multi-process tests: the real `amf-selector serve` binary and Rust clients in this process,
//! talking over iceoryx2 shared memory.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use amf_bridge::client::{Client, ClientError, ClientOptions};
use amf_bridge::request::{OwnedMatrix, RankRequest, RequestParams};
use amf_bridge::view::Objective;
use amf_bridge::wire::{ErrorCode, FieldId, PROTOCOL_VERSION};
use amf_selector::engine::EngineOptions;
use amf_selector::handler::{rank_request, HandlerConfig};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// A selector process that is killed when dropped.
struct Selector {
    child: Child,
    instance: String,
}

impl Selector {
    fn start(instance: &str) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_amf-selector"))
            .args(["serve", "--instance", instance])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("start amf-selector");
        let stdout = child.stdout.take().unwrap();
        let mut line = String::new();
        BufReader::new(stdout)
            .read_line(&mut line)
            .expect("read ready line");
        assert!(
            line.starts_with("ready"),
            "selector did not become ready: {line:?}"
        );
        Self {
            child,
            instance: instance.to_string(),
        }
    }

    fn signal(&self, signal: Signal) {
        kill(Pid::from_raw(self.child.id() as i32), signal).unwrap();
    }

    fn wait(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Some(status) = self.child.try_wait().unwrap() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Selector {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn unique(name: &str) -> String {
    format!("rs-{name}-{}", std::process::id())
}

/// A small deterministic pseudo-random request (xorshift; no dependency).
fn request(seed: u64, objective: Objective) -> RankRequest {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        ((state >> 11) as f64 / (1u64 << 53) as f64) as f32 * 2.0 - 1.0
    };
    let (d, n, n_tasks, blocks_per_task, rows_per_block) = (16, 200, 5, 3, 4);
    let k = n_tasks * blocks_per_task;
    let r = k * rows_per_block;
    RankRequest {
        conditioning: Some(OwnedMatrix::new(
            (0..10 * d).map(|_| next()).collect(),
            10,
            d,
        )),
        targets: OwnedMatrix::new((0..n * d).map(|_| next()).collect(), n, d),
        target_weights: None,
        target_tasks: Some((0..n as u32).map(|i| i % n_tasks as u32).collect()),
        candidates: OwnedMatrix::new((0..r * d).map(|_| next()).collect(), r, d),
        candidate_block: (0..r as u32).map(|i| i / rows_per_block as u32).collect(),
        block_task: (0..k as u32).map(|b| b / blocks_per_task as u32).collect(),
        block_weight: Some((0..k).map(|_| next().abs() + 0.1).collect()),
        task_counts: Some(vec![0, 2, 1, 0, 5]),
        params: RequestParams {
            objective,
            batch_size: 3,
            ..RequestParams::default()
        },
    }
}

fn options() -> ClientOptions {
    ClientOptions {
        timeout: Duration::from_secs(20),
        connect_timeout: Duration::from_secs(5),
        max_request_bytes: 1 << 20,
    }
}

fn in_process(request: &RankRequest) -> amf_bridge::outcome::RankOutcome {
    let (header, payload) = request.encode(1);
    let config = HandlerConfig {
        limits: Default::default(),
        defaults: Default::default(),
        engine: EngineOptions::default(),
    };
    rank_request(&header, bytemuck::cast_slice(&payload), &config).unwrap()
}

#[test]
fn served_answers_equal_in_process_answers_bit_for_bit() {
    let selector = Selector::start(&unique("roundtrip"));
    let mut client = Client::connect(&selector.instance, options()).unwrap();
    for (seed, objective) in Objective::ALL.iter().enumerate() {
        let request = request(seed as u64, *objective);
        let served = client.rank(&request).unwrap();
        let local = in_process(&request);
        assert_eq!(served.ranking, local.ranking, "{objective:?}");
        assert_eq!(served.picks, local.picks, "{objective:?}");
        assert_eq!(served.picks.len(), 3);
        for (a, b) in served.diagnostics.iter().zip(&local.diagnostics) {
            assert!(a.mean_posterior_variance.to_bits() == b.mean_posterior_variance.to_bits());
            assert_eq!(a.n_targets, b.n_targets);
        }
    }
}

#[test]
fn bad_input_is_answered_with_the_field_and_the_next_request_succeeds() {
    let selector = Selector::start(&unique("badinput"));
    let mut client = Client::connect(&selector.instance, options()).unwrap();

    let mut bad = request(1, Objective::Amf);
    bad.targets.data[17] = f32::NAN;
    match client.rank(&bad) {
        Err(ClientError::Rejected(e)) => {
            assert_eq!((e.code, e.field), (ErrorCode::NonFinite, FieldId::Targets));
            assert!(e.message.contains("targets"), "{}", e.message);
        }
        other => panic!("expected a rejection, got {other:?}"),
    }

    let mut bad = request(2, Objective::Amf);
    bad.block_task[0] = 99;
    bad.params.n_tasks = Some(5);
    assert!(
        matches!(client.rank(&bad), Err(ClientError::Rejected(e)) if e.field == FieldId::BlockTask)
    );

    // A client of another protocol version.
    let id = client.take_request_id();
    let (mut header, payload) = request(3, Objective::Amf).encode(id);
    header.protocol_version = PROTOCOL_VERSION + 1;
    let raw = client.send_raw(&header, &payload).unwrap();
    assert_eq!(raw.header.status, ErrorCode::VersionMismatch.code());
    assert_eq!(raw.header.request_id, id);

    let good = request(4, Objective::Amf);
    assert_eq!(
        client.rank(&good).unwrap().ranking,
        in_process(&good).ranking
    );
}

#[test]
fn several_clients_at_once_each_get_their_own_answers() {
    let selector = Selector::start(&unique("concurrent"));
    let handles: Vec<_> = (0..4)
        .map(|c| {
            let instance = selector.instance.clone();
            std::thread::spawn(move || {
                let mut client = Client::connect(&instance, options()).unwrap();
                for i in 0..15 {
                    let request = request(100 * c + i, Objective::ALL[(i % 5) as usize]);
                    let served = client.rank(&request).unwrap();
                    assert_eq!(served.picks, in_process(&request).picks);
                }
            })
        })
        .collect();
    for h in handles {
        h.join().unwrap();
    }
}

#[test]
fn connecting_without_a_selector_fails_fast_with_advice() {
    let start = Instant::now();
    let options = ClientOptions {
        connect_timeout: Duration::from_millis(200),
        ..options()
    };
    let err = Client::connect(&unique("nobody"), options)
        .err()
        .expect("connected to nothing");
    assert!(start.elapsed() < Duration::from_secs(5));
    assert!(
        err.to_string().contains("amf-selector serve --instance"),
        "{err}"
    );
}

#[test]
fn sigterm_stops_cleanly_and_a_killed_selector_can_be_replaced() {
    let instance = unique("lifecycle");
    let mut selector = Selector::start(&instance);
    selector.signal(Signal::SIGTERM);
    let status = selector
        .wait(Duration::from_secs(10))
        .expect("selector ignored SIGTERM");
    assert!(status.success(), "exit status {status:?}");

    let mut selector = Selector::start(&instance);
    selector.signal(Signal::SIGKILL);
    selector.wait(Duration::from_secs(10)).expect("SIGKILL");
    // A restart cleans the dead selector's resources and serves again.
    let selector = Selector::start(&instance);
    let mut client = Client::connect(&selector.instance, options()).unwrap();
    let request = request(9, Objective::Vtl);
    assert_eq!(
        client.rank(&request).unwrap().picks,
        in_process(&request).picks
    );
}

#[test]
fn a_second_selector_on_the_same_instance_is_refused() {
    let instance = unique("twice");
    let _first = Selector::start(&instance);
    let output = Command::new(env!("CARGO_BIN_EXE_amf-selector"))
        .args(["serve", "--instance", &instance])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("another selector"), "{stderr}");
}

#[test]
fn a_sigterm_followed_by_sigcont_while_stopped_still_stops_the_selector() {
    // iceoryx2 remembers only the last signal; the selector keeps its own termination flag.
    let mut selector = Selector::start(&unique("termcont"));
    selector.signal(Signal::SIGSTOP);
    selector.signal(Signal::SIGTERM);
    selector.signal(Signal::SIGCONT);
    let status = selector
        .wait(Duration::from_secs(10))
        .expect("selector missed the SIGTERM");
    assert!(status.success(), "exit status {status:?}");
}
