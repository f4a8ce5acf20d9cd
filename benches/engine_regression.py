"""The engine on W1 against another build of itself, alternated in one run: a regression check.

A change that slows W1 is a regression only when measured side by side: the machines are shared
and a figure from another day is not comparable. This runs ``w1_bench`` of two builds in turn
(``--repeats 1``, the default plan, a fresh process each), swapping which goes first every
round, and reports each build's engine seconds, the ratio of the medians, and the GEMM peak each
run measured beside it (a peak that moved between runs means the load moved too)::

    # the baseline: w1_bench of another commit, built in a clone of its own
    git clone -q . /tmp/base && git -C /tmp/base checkout -q fb9bf00 &&
        (cd /tmp/base && cargo build --release -p amf-selector --example w1_bench)
    cargo build --release -p amf-selector --example w1_bench
    .venv/bin/python benches/engine_regression.py \
        --baseline /tmp/base/target/release/examples/w1_bench

Writes benches/results/engine_regression_w1.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as h  # noqa: E402


def run_once(binary: Path, scratch: Path) -> dict[str, Any]:
    """Run ``binary --repeats 1`` once; return its engine seconds, picks and peaks."""
    out = scratch / "w1.json"
    subprocess.run(
        [str(binary), "--repeats", "1", "--out", str(out)],
        check=True,
        stdout=subprocess.DEVNULL,
        cwd=h.ROOT,
    )
    record = json.loads(out.read_text())
    (run,) = [r for r in record["workloads"][0]["runs"] if "default plan" in r["label"]]
    peaks = record["peak_gflops"]
    return {
        "seconds": run["best_seconds"],
        "picks": run["picks"],
        "phases": {p["phase"]: p["seconds"] for p in run["phases"]},
        "peak_f32_gflops": max(peaks[w]["f32_2_independent"] for w in ("before", "after")),
        "peak_f64_gflops": max(peaks[w]["f64_2_independent"] for w in ("before", "after")),
    }


def main() -> int:
    """Alternate the two builds, print the table and write the JSON; return the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, required=True, help="the other build's w1_bench")
    ap.add_argument("--bench-binary", type=Path, default=h.DEFAULT_BENCH_BINARY)
    ap.add_argument("--repeats", type=int, default=3, help="rounds (each runs both builds)")
    ap.add_argument(
        "--out", type=Path, default=h.ROOT / "benches/results/engine_regression_w1.json"
    )
    args = ap.parse_args()
    for binary in (args.baseline, args.bench_binary):
        if not binary.is_file():
            ap.error(f"{binary} is missing: build it with cargo build --release --example w1_bench")
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    builds = {"baseline": args.baseline, "this build": args.bench_binary}
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in builds}
    load_start = h.load_average()
    with tempfile.TemporaryDirectory() as scratch:
        for i in range(args.repeats):
            order = list(builds) if i % 2 == 0 else list(builds)[::-1]
            for name in order:
                result = run_once(builds[name], Path(scratch))
                runs[name].append(result)
                print(f"round {i + 1}: {name} {result['seconds']:.3f} s", flush=True)
    medians = {name: statistics.median(r["seconds"] for r in rs) for name, rs in runs.items()}
    picks = {name: rs[0]["picks"] for name, rs in runs.items()}
    ratio = medians["this build"] / medians["baseline"]
    print("\n| W1 engine (`w1_bench`) | median (s) | runs (s) | f32 / f64 peak beside it |")
    print("|---|---:|---|---|")
    for name, rs in runs.items():
        seconds = ", ".join(f"{r['seconds']:.2f}" for r in rs)
        peaks = ", ".join(f"{r['peak_f32_gflops']:.0f}/{r['peak_f64_gflops']:.0f}" for r in rs)
        print(f"| {name} | {medians[name]:.3f} | {seconds} | {peaks} |")
    print(f"\nthis build / baseline = {ratio:.3f}; picks {picks}")
    record = {
        "benchmark": "engine_regression_w1",
        "command": " ".join(["benches/engine_regression.py", *sys.argv[1:]]),
        "baseline": str(args.baseline),
        "machine": h.machine(),
        "load_average_start": load_start,
        "load_average_end": h.load_average(),
        "runs": runs,
        "median_seconds": medians,
        "ratio_this_to_baseline": ratio,
        "same_picks": len({tuple(p) for p in picks.values()}) == 1,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0 if record["same_picks"] else 1


if __name__ == "__main__":
    sys.exit(main())
