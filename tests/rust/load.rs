//! Load: 4 client processes × 2,500 requests of mixed sizes against one selector on this
//! machine's cores. Every request id is answered exactly once (each client checks the id and
//! the content of every answer; the selector's own count of answers equals the number sent),
//! latencies are reported (p50/p99, per size class), and the selector's memory is sampled from
//! `/proc/PID/status` during the run and must stay flat (last quarter against first quarter).
//!
//! Figures are printed and written to `benches/results/reliability.json` (section `load`).
//! `AMF_LOAD_REQUESTS` overrides the requests per client (default 2,500); `AMF_LOAD_CONFIG`, a
//! selector configuration text, replaces the defaults (e.g. `[service] spin_us = 0` to compare
//! with a selector that never polls).

mod support;

use std::io::Write;
use std::time::{Duration, Instant};

use amf_bridge::client::Client;
use amf_bridge::response::{decode_response, message_of};
use amf_bridge::view::Objective;
use amf_bridge::wire::RequestHeader;
use nix::sys::signal::Signal;
use serde_json::json;
use support::*;

const CLIENTS: usize = 4;
const WARMUP: usize = 30;

#[test]
fn child_role_entry_point() {
    run_role_if_requested(&[("load-client", role_load_client)]);
}

/// Size classes: (name, share in percent, targets, dimension).
const CLASSES: [(&str, u64, usize, usize); 3] = [
    ("small", 85, 64, 16),     // ~6 KB
    ("medium", 12, 1024, 128), // ~0.5 MB
    ("large", 3, 8192, 256),   // ~8.4 MB
];

fn class_of(draw: u64) -> usize {
    let p = draw % 100;
    if p < CLASSES[0].1 {
        0
    } else if p < CLASSES[0].1 + CLASSES[1].1 {
        1
    } else {
        2
    }
}

/// An encoded request and the ranked tasks of its answer.
type Template = (RequestHeader, Vec<u64>, Vec<u32>);

/// Sends `AMF_COUNT` requests of mixed sizes and writes `class latency_ns request_id` lines.
fn role_load_client() {
    let instance = std::env::var("AMF_INSTANCE").unwrap();
    let seed: u64 = std::env::var("AMF_SEED").unwrap().parse().unwrap();
    let count: usize = std::env::var("AMF_COUNT").unwrap().parse().unwrap();
    let out = std::env::var("AMF_OUT").unwrap();
    let mut client = Client::connect(&instance, options()).unwrap();
    // Two templates per class, encoded once; their answers are the reference.
    let mut templates: Vec<Vec<Template>> = Vec::new();
    for (c, &(_, _, n, d)) in CLASSES.iter().enumerate() {
        let mut variants = Vec::new();
        for v in 0..2u64 {
            let objective = Objective::ALL[((seed + v) % 3) as usize];
            let (header, payload) =
                request(seed * 100 + c as u64 * 10 + v, n, d, objective).encode(0);
            let mut h = header;
            h.request_id = client.take_request_id();
            let raw = client.send_raw(&h, &payload).unwrap();
            let outcome = decode_response(&raw.header, bytemuck::cast_slice(&raw.payload))
                .unwrap_or_else(|e| panic!("template {c}/{v} refused: {e}"));
            let tasks = outcome.ranking.iter().map(|t| t.task).collect();
            variants.push((header, payload, tasks));
        }
        templates.push(variants);
    }
    let mut rng = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    for _ in 0..WARMUP {
        let draw = next();
        let (h, p, _) = &templates[class_of(draw)][(draw >> 40) as usize % 2];
        let mut h = *h;
        h.request_id = client.take_request_id();
        client.send_raw(&h, p).unwrap();
    }
    println!("{TAG}warm");
    let mut lines = String::with_capacity(count * 32);
    let mut failures = 0;
    for _ in 0..count {
        let draw = next();
        let class = class_of(draw);
        let (h, p, tasks) = &templates[class][(draw >> 40) as usize % 2];
        let mut h = *h;
        h.request_id = client.take_request_id();
        let started = Instant::now();
        let raw = client.send_raw(&h, p);
        let took = started.elapsed();
        let ok = match &raw {
            Ok(raw) if raw.header.request_id == h.request_id && raw.header.status == 0 => {
                decode_response(&raw.header, bytemuck::cast_slice(&raw.payload))
                    .is_ok_and(|o| o.ranking.iter().map(|t| t.task).collect::<Vec<_>>() == *tasks)
            }
            Ok(raw) => {
                eprintln!(
                    "bad answer to {:#x}: id {:#x} status {} {}",
                    h.request_id,
                    raw.header.request_id,
                    raw.header.status,
                    message_of(&raw.header)
                );
                false
            }
            Err(e) => {
                eprintln!("no answer to {:#x}: {e}", h.request_id);
                false
            }
        };
        if !ok {
            failures += 1;
            continue;
        }
        lines.push_str(&format!("{class} {} {}\n", took.as_nanos(), h.request_id));
    }
    std::fs::File::create(&out)
        .unwrap()
        .write_all(lines.as_bytes())
        .unwrap();
    println!("{TAG}done failures={failures}");
}

fn percentile(sorted: &[u64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i] as f64 / 1e3
}

/// `VmRSS` and `RssAnon` of `pid` in KiB.
fn memory(pid: i32) -> Option<(u64, u64)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
    };
    Some((field("VmRSS:")?, field("RssAnon:")?))
}

fn mean(v: &[u64]) -> f64 {
    v.iter().sum::<u64>() as f64 / v.len().max(1) as f64
}

#[test]
fn four_clients_of_mixed_sizes_every_request_answered_exactly_once_memory_flat() {
    let count: usize = std::env::var("AMF_LOAD_REQUESTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2500);
    let instance = unique("load");
    let config = std::env::var("AMF_LOAD_CONFIG").ok();
    let mut selector = Selector::start(&instance, config.as_deref(), &[]);
    let pid = selector.pid();
    let started = Instant::now();
    let clients: Vec<Proc> = (0..CLIENTS)
        .map(|i| {
            spawn_role(
                "load-client",
                &[
                    ("AMF_INSTANCE", instance.clone()),
                    ("AMF_SEED", (i + 1).to_string()),
                    ("AMF_COUNT", count.to_string()),
                    (
                        "AMF_OUT",
                        selector
                            .dir
                            .join(format!("client{i}.txt"))
                            .display()
                            .to_string(),
                    ),
                ],
                selector.dir.join(format!("client{i}.log")),
            )
        })
        .collect();
    for c in &clients {
        c.expect_line(&format!("{TAG}warm"), Duration::from_secs(120));
    }
    let measured_from = Instant::now();
    // Sample the selector's memory until every client is done.
    let mut samples: Vec<(f64, u64, u64)> = Vec::new();
    let mut done = [false; CLIENTS];
    let mut failures = 0u64;
    while done.iter().any(|d| !d) {
        if let Some((rss, anon)) = memory(pid) {
            samples.push((measured_from.elapsed().as_secs_f64(), rss, anon));
        }
        for (i, c) in clients.iter().enumerate() {
            while let Ok(line) = c.lines.try_recv() {
                if let Some(at) = line.find(&format!("{TAG}done failures=")) {
                    failures += line[at + TAG.len() + 14..].trim().parse::<u64>().unwrap();
                    done[i] = true;
                }
            }
        }
        assert!(
            started.elapsed() < Duration::from_secs(600),
            "the load run took more than 10 minutes"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let wall = measured_from.elapsed();
    assert_eq!(
        failures,
        0,
        "clients reported failed requests (see their logs in {})",
        selector.dir.display()
    );

    // Every id answered exactly once, with its own id (checked by the clients).
    let mut ids = std::collections::BTreeSet::new();
    let mut latencies: Vec<Vec<u64>> = vec![Vec::new(); CLASSES.len()];
    for i in 0..CLIENTS {
        let text = std::fs::read_to_string(selector.dir.join(format!("client{i}.txt"))).unwrap();
        for line in text.lines() {
            let mut it = line.split(' ');
            let class: usize = it.next().unwrap().parse().unwrap();
            let ns: u64 = it.next().unwrap().parse().unwrap();
            let id: u64 = it.next().unwrap().parse().unwrap();
            assert!(ids.insert(id), "request id {id:#x} answered twice");
            latencies[class].push(ns);
        }
    }
    let total = CLIENTS * count;
    assert_eq!(ids.len(), total, "answers lost");
    // The selector's own count: every request sent (templates, warm-up, measured) answered once.
    selector.proc.signal(Signal::SIGTERM);
    assert!(selector
        .proc
        .wait_exit(Duration::from_secs(20))
        .unwrap()
        .success());
    let stderr = selector.proc.stderr();
    let answered: usize = stderr
        .lines()
        .find_map(|l| l.split("stopped answered=").nth(1))
        .and_then(|v| v.trim().parse().ok())
        .expect("the selector reports how many requests it answered");
    let sent = CLIENTS * (count + WARMUP + 2 * CLASSES.len());
    assert_eq!(
        answered, sent,
        "the selector answered {answered} requests, {sent} were sent"
    );

    let mut all: Vec<u64> = latencies.iter().flatten().copied().collect();
    all.sort_unstable();
    let mut per_class = serde_json::Map::new();
    for (c, l) in latencies.iter_mut().enumerate() {
        l.sort_unstable();
        per_class.insert(
            CLASSES[c].0.to_string(),
            json!({"requests": l.len(), "targets": CLASSES[c].2, "dim": CLASSES[c].3,
                   "request_bytes": request(0, CLASSES[c].2, CLASSES[c].3, Objective::Amf).encode(0).0.payload_bytes,
                   "p50_us": percentile(l, 0.5), "p99_us": percentile(l, 0.99)}),
        );
    }
    // Memory: last quarter against first quarter of the samples.
    let q = samples.len() / 4;
    assert!(q >= 2, "too few memory samples ({})", samples.len());
    let rss: Vec<u64> = samples.iter().map(|s| s.1).collect();
    let anon: Vec<u64> = samples.iter().map(|s| s.2).collect();
    let (rss_first, rss_last) = (mean(&rss[..q]), mean(&rss[rss.len() - q..]));
    let (anon_first, anon_last) = (mean(&anon[..q]), mean(&anon[anon.len() - q..]));
    let anon_max_first = *anon[..q].iter().max().unwrap();
    let anon_max_last = *anon[anon.len() - q..].iter().max().unwrap();
    let figures = json!({
        "clients": CLIENTS,
        "requests_per_client": count,
        "requests": total,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "selector_config": config.unwrap_or_default(),
        "wall_s": wall.as_secs_f64(),
        "throughput_per_s": total as f64 / wall.as_secs_f64(),
        "lost": 0,
        "duplicated": 0,
        "selector_answered": answered,
        "latency_p50_us": percentile(&all, 0.5),
        "latency_p99_us": percentile(&all, 0.99),
        "latency_max_us": percentile(&all, 1.0),
        "per_class": per_class,
        "memory_samples": samples.len(),
        "vm_rss_kib_first_quarter_mean": rss_first,
        "vm_rss_kib_last_quarter_mean": rss_last,
        "rss_anon_kib_first_quarter_mean": anon_first,
        "rss_anon_kib_last_quarter_mean": anon_last,
        "rss_anon_kib_first_quarter_max": anon_max_first,
        "rss_anon_kib_last_quarter_max": anon_max_last,
    });
    println!(
        "FIGURE load: {}",
        serde_json::to_string_pretty(&figures).unwrap()
    );
    record_figures("load", figures);
    // Flat: the heap of the last quarter is within 10% (or 8 MiB) of the first quarter's.
    let allowed = (anon_max_first as f64 * 1.10).max(anon_max_first as f64 + 8192.0);
    assert!(
        (anon_max_last as f64) <= allowed,
        "selector heap grew from {anon_max_first} KiB to {anon_max_last} KiB (RssAnon, max of first/last quarter)"
    );
}
