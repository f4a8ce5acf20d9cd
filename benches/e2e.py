"""W1/W2 end to end through the service: client send to ranking received, in one run.

One run measures, in this order, on the same machine:

1. the engine alone (``w1_bench``: the machine's GEMM peak before and after, the per-phase
   profile and GFLOP/s, the engine's working memory in a fresh process);
2. the GEMM peak again (``w1_bench --peak-only``), for the FLOP lower bound of this run;
3. the request through the real service: ``amf-selector serve`` in its own process, the
   request loaned from the Python client and written in place (zero copy), the clock started at
   ``RequestLoan.send`` and stopped when the ranking is decoded; the selector's own
   ``decode`` (validation: every length, offset, id and a finite check of every float),
   ``compute`` and ``encode`` times come back in the answer;
4. (W1) the best straightforward numpy implementation of the same math in this process
   (``benches/numpy_baseline.py``), interleaved with the service requests so both see the same
   load; the picks are compared;
5. the selector's working memory beyond the request during the first request of a fresh
   selector process: peak resident set (``VmHWM`` after ``clear_refs``) minus the resident set
   before the request minus the shared-memory pages it mapped for the request (``RssShmem``
   growth), with a sampled peak of its anonymous memory (``RssAnon``, every 2 ms) beside it.

The lower bound is the one of ``w1_bench``: B*2*N*R*d at the f32 peak plus one whitening
(n_D*d^2 + d^3/3 + (N+R)*d^2) at the f64 peak, each peak the best two-thread rate measured in
this run. The data are i.i.d. uniform(-0.5, 0.5) float32 (numpy's generator, seed 1).

Run (W1, ~2-3 minutes on 2 cores; prebuilt binaries)::

    cargo build --release -p amf-selector --bin amf-selector --example w1_bench
    env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE .venv/bin/python benches/e2e.py

W2 on a quiet machine, pinned to two cores (~8-12 minutes; no numpy; ~2.5 GB of /dev/shm)::

    taskset -c 0,1 .venv/bin/python benches/e2e.py --workload w2 --repeats 1

Writes benches/results/e2e_<workload>.json and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as h  # noqa: E402
import numpy_baseline as nb  # noqa: E402

SHAPES: dict[str, dict[str, int]] = {
    "w1": nb.SHAPES["w1"],
    "w2": dict(
        tasks=50, targets=100_000, blocks=500, block_rows=50, dim=2048, conditioning=10_000, batch=4
    ),
    "small": nb.SHAPES["small"],
}


def bound(shape: dict[str, int], peak: dict[str, float]) -> dict[str, float]:
    """FLOP lower bound of a workload at the two-thread peaks of ``peak``.

    Parameters
    ----------
    shape : dict
        Workload shape (``targets``, ``blocks``, ``block_rows``, ``dim``, ``conditioning``,
        ``batch``).
    peak : dict
        GEMM rates in GFLOP/s as ``w1_bench --peak-only`` prints them.

    Returns
    -------
    dict
        ``cross_flops``, ``whitening_flops``, the peaks used and ``seconds``.
    """
    n, d, nd = shape["targets"], shape["dim"], shape["conditioning"]
    r = shape["blocks"] * shape["block_rows"]
    cross = shape["batch"] * 2.0 * n * r * d
    whitening = nd * d * d + d**3 / 3 + (n + r) * d * d
    pf32 = max(peak["f32_2_independent"], peak["f32_2_rayon"])
    pf64 = max(peak["f64_2_independent"], peak["f64_2_rayon"])
    return dict(
        cross_flops=cross,
        whitening_flops=whitening,
        peak_f32_gflops=pf32,
        peak_f64_gflops=pf64,
        seconds=cross / (pf32 * 1e9) + whitening / (pf64 * 1e9),
    )


def measure_peak(bench_binary: Path) -> dict[str, float]:
    """Run ``w1_bench --peak-only`` and return its GEMM rates (GFLOP/s).

    Parameters
    ----------
    bench_binary : Path
        The prebuilt ``w1_bench`` example.

    Returns
    -------
    dict
        ``f32_1``, ``f64_1``, ``f32_2_rayon``, ``f64_2_rayon``, ``f32_2_independent``,
        ``f64_2_independent``.
    """
    out = subprocess.run(
        [str(bench_binary), "--peak-only"], check=True, capture_output=True, text=True
    ).stdout
    peak: dict[str, float] = json.loads(out.strip().splitlines()[-1])
    return peak


def engine_profile(bench_binary: Path, workload: str, repeats: int, out: Path) -> dict[str, Any]:
    """Run the engine-only benchmark (``w1_bench``) and return its JSON.

    Parameters
    ----------
    bench_binary : Path
        The prebuilt ``w1_bench`` example.
    workload : str
        ``"w1"`` or ``"w2"``.
    repeats : int
        Repeats of the W1 run (W2 runs once).
    out : Path
        Where ``w1_bench`` writes its JSON.

    Returns
    -------
    dict
        The JSON of ``w1_bench``.
    """
    cmd = [str(bench_binary), "--repeats", str(repeats), "--out", str(out)]
    if workload == "w2":
        cmd += ["--w2", "--skip-w1"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    doc: dict[str, Any] = json.loads(out.read_text())
    return doc


def fill_request(loan: Any, shape: dict[str, int], seed: int = 1) -> None:
    """Write the synthetic request of ``numpy_baseline.make_request`` into a loan, in place.

    Parameters
    ----------
    loan : amf_selector.RequestLoan
        The loaned request.
    shape : dict
        Workload shape.
    seed : int, optional
        Seed of numpy's default generator (same stream as ``make_request``).
    """
    rng = np.random.default_rng(seed)
    for view in (loan.targets, loan.conditioning, loan.candidates):
        if view.size:
            rng.random(view.shape, dtype=np.float32, out=view)
            view -= np.float32(0.5)
    r = shape["blocks"] * shape["block_rows"]
    loan.candidate_block[:] = np.arange(r, dtype=np.uint32) // shape["block_rows"]
    loan.block_task[:] = np.arange(shape["blocks"], dtype=np.uint32) % shape["tasks"]
    loan.target_tasks[:] = np.arange(shape["targets"], dtype=np.uint32) % shape["tasks"]


def service_request(
    client: Any, selector: h.Selector, shape: dict[str, int], *, sample_memory: bool
) -> dict[str, Any]:
    """Loan, fill, send one request; time it and watch the selector's memory.

    Parameters
    ----------
    client : amf_selector.Client
        Connected client.
    selector : _harness.Selector
        The selector process (its memory is read from /proc).
    shape : dict
        Workload shape.
    sample_memory : bool
        Also sample the selector's anonymous memory every 2 ms during the request (for the
        first request of a fresh selector only: the sampling thread takes CPU time from the
        selector on a 2-core machine, so timed requests run without it).

    Returns
    -------
    dict
        ``seconds`` (send to ranking received), the selector's ``timings``, ``picks``, the
        request's ``payload_bytes`` and the memory figures.
    """
    r = shape["blocks"] * shape["block_rows"]
    with client.loan(
        n_targets=shape["targets"],
        n_candidates=r,
        dim=shape["dim"],
        n_blocks=shape["blocks"],
        n_tasks=shape["tasks"],
        n_conditioning=shape["conditioning"],
        target_tasks=True,
    ) as req:
        fill_request(req, shape)
        payload = req.payload_bytes
        reset = h.reset_peak_rss(selector.pid)
        before = h.proc_status(selector.pid)
        cpu0 = h.cpu_seconds(selector.pid)
        sampler = h.AnonSampler(selector.pid) if sample_memory else contextlib.nullcontext()
        with sampler:
            started = time.perf_counter()
            ranking = req.send(objective="amf", batch_size=shape["batch"], n_tasks=shape["tasks"])
            seconds = time.perf_counter() - started
        cpu = h.cpu_seconds(selector.pid) - cpu0
        after = h.proc_status(selector.pid)
    shm_growth = max(0, after.get("RssShmem", 0) - before.get("RssShmem", 0))
    extra = after["VmHWM"] - before["VmRSS"] - shm_growth if reset else None
    return dict(
        seconds=seconds,
        selector_cpu_seconds=cpu,
        timings=dict(ranking.timings),
        picks=[int(p) for p in ranking.picks],
        scores={int(t): float(s) for t, s in zip(ranking.tasks, ranking.scores, strict=True)},
        payload_bytes=payload,
        memory=dict(
            before=before,
            after=after,
            shm_growth_bytes=shm_growth,
            extra_bytes=extra,
            extra_fraction=None if extra is None else extra / payload,
            **(
                dict(
                    anon_growth_peak_bytes=max(0, sampler.peak - before.get("RssAnon", 0)),
                    anon_growth_peak_fraction=max(0, sampler.peak - before.get("RssAnon", 0))
                    / payload,
                    anon_samples=sampler.samples,
                )
                if isinstance(sampler, h.AnonSampler)
                else {}
            ),
        ),
    )


def main() -> None:
    """Run the whole comparison, print the tables and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workload", choices=sorted(SHAPES), default="w1")
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="timed service requests (and numpy runs), after one memory-sampled first request",
    )
    ap.add_argument("--engine-repeats", type=int, default=3, help="w1_bench repeats (W1)")
    ap.add_argument("--no-engine", action="store_true", help="skip the engine-only benchmark")
    ap.add_argument(
        "--numpy",
        choices=("auto", "yes", "no"),
        default="auto",
        help="numpy baseline in the same run (auto: W1 and small only)",
    )
    ap.add_argument("--binary", type=Path, default=h.DEFAULT_BINARY)
    ap.add_argument("--bench-binary", type=Path, default=h.DEFAULT_BENCH_BINARY)
    ap.add_argument("--out", type=Path, help="default benches/results/e2e_<workload>.json")
    args = ap.parse_args()
    out = args.out or h.ROOT / f"benches/results/e2e_{args.workload}.json"
    shape = SHAPES[args.workload]
    with_numpy = args.numpy == "yes" or (args.numpy == "auto" and args.workload != "w2")
    for var in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        if with_numpy and var in os.environ:
            print(f"warning: {var} is set; OpenBLAS may not use its best kernel", file=sys.stderr)
    log: list[str] = []

    def note(msg: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')} load {h.load_average()}] {msg}"
        log.append(line)
        print(line, file=sys.stderr)

    load_start = h.load_average()
    engine = None
    with tempfile.TemporaryDirectory() as tmp:
        if not args.no_engine and args.workload in ("w1", "w2"):
            note("engine alone (w1_bench) ...")
            engine = engine_profile(
                args.bench_binary, args.workload, args.engine_repeats, Path(tmp) / "engine.json"
            )
        note("GEMM peak ...")
        peak = measure_peak(args.bench_binary)
        note(f"peak {json.dumps({k: round(v, 1) for k, v in peak.items()})}")

        req_bytes = 4 * (
            shape["targets"] * (shape["dim"] + 1)
            + shape["conditioning"] * shape["dim"]
            + shape["blocks"] * shape["block_rows"] * (shape["dim"] + 1)
            + shape["blocks"]
        )
        config = Path(tmp) / "selector.toml"
        config.write_text(f"[limits]\nmax_request_bytes = {max(1 << 30, 2 * req_bytes)}\n")
        np_req = nb.make_request(shape) if with_numpy else None

        import amf_selector

        requests: list[dict[str, Any]] = []
        numpy_runs: list[dict[str, Any]] = []
        with h.Selector(args.binary, f"bench-e2e-{os.getpid()}", config) as selector:
            with amf_selector.Client(
                selector.instance, timeout=3600.0, max_request_bytes=req_bytes + (1 << 20)
            ) as client:
                # The first request of the fresh selector gives the memory figure; it is
                # sampled, so it is left out of the timing statistics.
                for rep in range(args.repeats + 1):
                    res = service_request(client, selector, shape, sample_memory=rep == 0)
                    res["fresh_process"] = rep == 0
                    requests.append(res)
                    t = res["timings"]
                    note(
                        f"service {res['seconds']:.3f} s, {res['selector_cpu_seconds']:.2f} "
                        f"selector CPU-s (decode {t.get('decode', 0):.3f}, "
                        f"compute {t.get('compute', 0):.3f}, encode {t.get('encode', 0):.4f}); "
                        f"extra memory {res['memory']['extra_fraction']:.1%} of the request"
                    )
                    if np_req is not None and rep > 0:
                        ref = nb.rank_numpy(np_req, shape["tasks"], shape["batch"])
                        numpy_runs.append(ref)
                        note(f"numpy {ref['seconds']:.3f} s, picks {ref['picks']}")
        note("GEMM peak again ...")
        peak_after = measure_peak(args.bench_binary)
    peak_best = {k: max(peak[k], peak_after[k]) for k in peak}
    b = bound(shape, peak_best)
    timed = requests[1:]
    med = statistics.median(r["seconds"] for r in timed)
    med_decode = statistics.median(r["timings"].get("decode", 0.0) for r in timed)
    med_compute = statistics.median(r["timings"].get("compute", 0.0) for r in timed)
    med_encode = statistics.median(r["timings"].get("encode", 0.0) for r in timed)
    fresh = requests[0]["memory"]
    doc: dict[str, Any] = dict(
        benchmark=f"e2e_{args.workload}",
        command=" ".join(["python", "benches/e2e.py", *sys.argv[1:]]),
        shape=shape,
        machine=h.machine(),
        load_average_start=load_start,
        load_average_end=h.load_average(),
        log=log,
        peak_gflops=dict(before=peak, after=peak_after, used=peak_best),
        bound=b,
        request_bytes=requests[0]["payload_bytes"],
        service=dict(
            requests=requests,
            median_seconds=med,
            median_decode_seconds=med_decode,
            median_compute_seconds=med_compute,
            median_encode_seconds=med_encode,
            median_transport_seconds=med - med_decode - med_compute - med_encode,
            ratio_to_bound=med / b["seconds"],
            best_ratio_to_bound=min(r["seconds"] for r in timed) / b["seconds"],
        ),
        memory_fresh_selector=fresh,
        engine=engine,
    )
    if numpy_runs:
        np_med = statistics.median(r["seconds"] for r in numpy_runs)
        picks_same = all(r["picks"] == requests[0]["picks"] for r in numpy_runs + requests)
        sel_scores = requests[0]["scores"]
        rel = max(abs(sel_scores[t] - s) / abs(s) for t, s in numpy_runs[0]["scores"].items() if s)
        doc["numpy"] = dict(
            version=np.__version__,
            blas=nb.blas_info(),
            seconds=[r["seconds"] for r in numpy_runs],
            median_seconds=np_med,
            phases=numpy_runs[0]["phases"],
            picks=numpy_runs[0]["picks"],
            same_picks=picks_same,
            max_relative_score_difference=rel,
            ratio_numpy_over_e2e=np_med / med,
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    print_tables(doc)
    print(f"\nwrote {out}")


def print_tables(doc: dict[str, Any]) -> None:
    """Print the Markdown tables of one run.

    Parameters
    ----------
    doc : dict
        The JSON document of :func:`main`.
    """
    s, b, svc = doc["shape"], doc["bound"], doc["service"]
    print(
        f"\n### {doc['benchmark']}: T={s['tasks']}, N={s['targets']}, "
        f"R={s['blocks']}x{s['block_rows']}, d={s['dim']}, n_D={s['conditioning']}, "
        f"B={s['batch']} (load {doc['load_average_start']} -> {doc['load_average_end']})\n"
    )
    print(
        f"Peak (best 2-thread GEMM this run): f32 {b['peak_f32_gflops']:.0f}, "
        f"f64 {b['peak_f64_gflops']:.0f} GFLOP/s; FLOP bound **{b['seconds']:.2f} s**; "
        f"request {doc['request_bytes'] / 1e6:.1f} MB.\n"
    )
    print("| | median (s) | runs (s) | x bound |")
    print("|---|---:|---|---:|")
    first, *rest = svc["requests"]
    runs = ", ".join(f"{r['seconds']:.3f}" for r in rest)
    print(
        f"| end to end (send -> ranking; first request of the fresh selector, memory-sampled "
        f"and not counted: {first['seconds']:.3f}) | {svc['median_seconds']:.3f} | {runs} "
        f"| {svc['ratio_to_bound']:.2f} (best {svc['best_ratio_to_bound']:.2f}) |"
    )
    cpus = ", ".join(f"{r['selector_cpu_seconds']:.2f}" for r in rest)
    print(f"| selector CPU-seconds per request | | {cpus} | |")
    for key, label in (
        ("decode", "selector: validation (decode)"),
        ("compute", "selector: engine (compute)"),
        ("encode", "selector: answer (encode)"),
    ):
        med = svc[f"median_{key}_seconds"]
        print(f"| {label} | {med:.4f} | | {med / b['seconds']:.2f} |")
    print(f"| transport + client (rest) | {svc['median_transport_seconds']:.4f} | | |")
    eng = doc.get("engine")
    if eng and eng.get("workloads"):
        w = eng["workloads"][0]
        run = w["runs"][0]
        pf32, pf64 = b["peak_f32_gflops"], b["peak_f64_gflops"]
        runs = ", ".join(f"{x:.3f}" for x in run["seconds"])
        cpus = ", ".join(f"{x:.2f}" for x in run["cpu_seconds"])
        print(
            f"\nEngine alone (w1_bench; runs {runs} s, CPU-s {cpus}): best "
            f"{run['best_seconds']:.3f} s = {run['best_seconds'] / b['seconds']:.2f} x bound\n"
        )
        print("| phase | seconds | GFLOP | GFLOP/s | % of f32 peak | % of f64 peak |")
        print("|---|---:|---:|---:|---:|---:|")
        for p in run["phases"]:
            g = p["gflops"]
            print(
                f"| {p['phase']} | {p['seconds']:.3f} | {p['gflop']:.1f} | {g:.1f} "
                f"| {100 * g / pf32:.0f}% | {100 * g / pf64:.0f}% |"
            )
        m = w.get("memory_fresh_process") or {}
        if m.get("extra_rss_bytes"):
            print(
                f"\nEngine working memory (fresh process): {m['extra_rss_bytes'] / 1e6:.1f} MB "
                f"= {100 * m['extra_rss_bytes'] / m['request_bytes']:.1f}% of the request"
            )
    mem = doc["memory_fresh_selector"]
    if mem.get("extra_bytes") is not None:
        print(
            f"\nSelector working memory beyond the request (first request, fresh selector): "
            f"{mem['extra_bytes'] / 1e6:.1f} MB = **{100 * mem['extra_fraction']:.1f}%** "
            f"of {doc['request_bytes'] / 1e6:.1f} MB (sampled anonymous peak "
            f"{mem['anon_growth_peak_bytes'] / 1e6:.1f} MB)"
        )
    npy = doc.get("numpy")
    if npy:
        print(
            f"\nnumpy {npy['version']} in-process, median {npy['median_seconds']:.3f} s "
            f"(runs {', '.join(f'{x:.3f}' for x in npy['seconds'])}): numpy / end to end = "
            f"**{npy['ratio_numpy_over_e2e']:.2f}x**; same picks {npy['same_picks']}, "
            f"max relative score difference {npy['max_relative_score_difference']:.1e}"
        )


if __name__ == "__main__":
    main()
