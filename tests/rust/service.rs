//! Multi-process tests: the real `amf-selector serve` binary and Rust clients in this process,
//! talking over iceoryx2 shared memory.

mod support;

use std::process::Command;
use std::time::{Duration, Instant};

use amf_bridge::client::{Client, ClientError, ClientOptions};
use amf_bridge::request::RankRequest;
use amf_bridge::view::Objective;
use amf_bridge::wire::{ErrorCode, FieldId, PROTOCOL_VERSION};
use amf_selector::engine::EngineOptions;
use amf_selector::handler::{rank_request, HandlerConfig};
use nix::sys::signal::Signal;
use support::{unique, Selector};

fn start(instance: &str) -> Selector {
    Selector::start(instance, None, &[])
}

/// The request of `support::request` with 200 targets of d = 16, B = 3 and seed 0.
fn request(seed: u64, objective: Objective) -> RankRequest {
    let mut r = support::request(seed, 200, 16, objective);
    r.params.batch_size = 3;
    r.params.seed = 0;
    r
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
    let selector = start(&unique("roundtrip"));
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
    let selector = start(&unique("badinput"));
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
    let selector = start(&unique("concurrent"));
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
    let mut selector = start(&instance);
    selector.proc.signal(Signal::SIGTERM);
    let status = selector
        .proc
        .wait_exit(Duration::from_secs(10))
        .expect("selector ignored SIGTERM");
    assert!(status.success(), "exit status {status:?}");

    let mut selector = start(&instance);
    selector.proc.signal(Signal::SIGKILL);
    selector
        .proc
        .wait_exit(Duration::from_secs(10))
        .expect("SIGKILL");
    // A restart cleans the dead selector's resources and serves again.
    let selector = start(&instance);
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
    let _first = start(&instance);
    let output = Command::new(support::selector_bin())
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
    let mut selector = start(&unique("termcont"));
    selector.proc.signal(Signal::SIGSTOP);
    selector.proc.signal(Signal::SIGTERM);
    selector.proc.signal(Signal::SIGCONT);
    let status = selector
        .proc
        .wait_exit(Duration::from_secs(10))
        .expect("selector missed the SIGTERM");
    assert!(status.success(), "exit status {status:?}");
}

/// `engine.device`: "cuda" on a machine without a usable GPU stops the service at start-up with
/// an error naming the setting and the reason; "auto" serves, with every answer computed and
/// reported on the CPU (`device_fallback` = no_gpu for rankings with cross products) and equal
/// to a CPU-only selector's. On a GPU machine (AMF_EXPECT_CUDA set) "cuda" serves instead.
#[test]
fn the_engine_device_setting_is_honoured_and_reported() {
    use amf_bridge::outcome::{ComputeDevice, DeviceFallback};
    let expect_gpu = std::env::var_os("AMF_EXPECT_CUDA").is_some();
    let mut cuda = Selector::spawn(&unique("cuda"), Some("[engine]\ndevice = \"cuda\"\n"), &[]);
    if expect_gpu {
        cuda.proc.expect_line("ready", Duration::from_secs(60));
        let mut client = Client::connect(&cuda.instance, options()).unwrap();
        let served = client.rank(&request(5, Objective::Amf)).unwrap();
        assert_eq!(served.device.device, ComputeDevice::Cuda);
    } else {
        let status = cuda
            .proc
            .wait_exit(Duration::from_secs(30))
            .expect("a cuda selector without a GPU must exit");
        assert_eq!(status.code(), Some(2), "{}", cuda.proc.stderr());
        let stderr = support::strip_ansi(&cuda.proc.stderr());
        assert!(
            stderr.contains("engine.device = \"cuda\"") && stderr.contains("no usable CUDA GPU"),
            "{stderr}"
        );
    }
    let auto = start_with(
        &unique("auto"),
        "[engine]\ndevice = \"auto\"\ngpu_min_gflop = 0\n",
    );
    let mut client = Client::connect(&auto.instance, options()).unwrap();
    for (seed, objective) in Objective::ALL.iter().enumerate() {
        let request = request(seed as u64, *objective);
        let served = client.rank(&request).unwrap();
        if expect_gpu {
            continue; // the GPU's answers are checked against the reference elsewhere
        }
        let local = in_process(&request);
        assert_eq!(served.ranking, local.ranking, "{objective:?}");
        assert_eq!(served.picks, local.picks, "{objective:?}");
        assert_eq!(served.device.device, ComputeDevice::Cpu);
        let expected = match objective {
            Objective::Uniform | Objective::Rebalance => DeviceFallback::Unsupported,
            _ if local.device.precision == amf_bridge::outcome::CrossPrecision::None
                && *objective != Objective::Uncertainty =>
            {
                DeviceFallback::Unsupported
            }
            _ => DeviceFallback::NoGpu,
        };
        assert_eq!(served.device.fallback, expected, "{objective:?}");
    }
}

fn start_with(instance: &str, config: &str) -> Selector {
    Selector::start(instance, Some(config), &[])
}
