"""W1/W2 end to end through the service on a GPU, beside the CPU, in one run.

Selectors serve in turn on the same machine: one with ``engine.device = "cuda"`` (f32 cross
products) and the default ``engine.threads`` (the machine's cores, at most 16: validation and κ
run on them), the same with two threads for its host work (what a host that spares the
fine-tuning job its cores would set), one with TF32 products with ``--tf32``, and one CPU-only
with ``engine.threads`` = the machine's cores. Each request is
loaned from the Python client and written in place (zero copy); the clock starts at
``RequestLoan.send`` and stops when the ranking is decoded. The GPU selector registers
the request's shared memory with CUDA once (the first request of each loan slot) and copies
from it at link speed afterwards, so the first request of a fresh selector is reported apart.

Run on a machine with an NVIDIA GPU, from the repository root (prebuilt binary, the CUDA 13
libraries on LD_LIBRARY_PATH; ``scripts/gpu_test.sh`` does both)::

    python benches/gpu_e2e.py --workload w1 --repeats 5

Writes benches/results/gpu_e2e_<workload>.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as h  # noqa: E402
import e2e  # noqa: E402


def serve_and_time(
    binary: Path, config_text: str, shape: dict[str, int], repeats: int, tag: str
) -> dict[str, Any]:
    """Start a selector with ``config_text``, send ``repeats + 1`` requests, return timings.

    Parameters
    ----------
    binary : Path
        The selector binary.
    config_text : str
        Its TOML configuration.
    shape : dict
        Workload shape.
    repeats : int
        Timed requests after the first one.
    tag : str
        Label of the run.

    Returns
    -------
    dict
        ``first`` (the fresh selector's first request) and ``requests`` (the timed ones), each
        with ``seconds``, the selector's ``timings``, ``picks``, ``scores`` and ``device``.
    """
    import amf_selector

    r = shape["blocks"] * shape["block_rows"]
    req_bytes = 4 * (
        shape["targets"] * (shape["dim"] + 1)
        + shape["conditioning"] * shape["dim"]
        + r * (shape["dim"] + 1)
        + shape["blocks"]
    )
    limits = f"[limits]\nmax_request_bytes = {max(1 << 30, 2 * req_bytes)}\n"
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "selector.toml"
        config.write_text(limits + config_text)
        log = Path(tmp) / "selector.log"
        with h.Selector(binary, f"bench-gpu-{tag}-{os.getpid()}", config, log=log) as selector:
            with amf_selector.Client(
                selector.instance, timeout=3600.0, max_request_bytes=req_bytes + (1 << 20)
            ) as client:
                for _ in range(repeats + 1):
                    with client.loan(
                        n_targets=shape["targets"],
                        n_candidates=r,
                        dim=shape["dim"],
                        n_blocks=shape["blocks"],
                        n_tasks=shape["tasks"],
                        n_conditioning=shape["conditioning"],
                        target_tasks=True,
                    ) as req:
                        e2e.fill_request(req, shape)
                        started = time.perf_counter()
                        ranking = req.send(
                            objective="amf", batch_size=shape["batch"], n_tasks=shape["tasks"]
                        )
                        seconds = time.perf_counter() - started
                    runs.append(
                        dict(
                            seconds=seconds,
                            timings=dict(ranking.timings),
                            picks=[int(p) for p in ranking.picks],
                            scores={
                                int(t): float(s)
                                for t, s in zip(ranking.tasks, ranking.scores, strict=True)
                            },
                            device=ranking.device,
                            cross_precision=ranking.cross_precision,
                            device_fallback=ranking.device_fallback,
                        )
                    )
                    print(
                        f"[{tag}] {seconds * 1e3:.1f} ms end to end, compute "
                        f"{ranking.timings['compute'] * 1e3:.1f} ms on {ranking.device} "
                        f"({ranking.cross_precision}, fallback {ranking.device_fallback}) "
                        f"load {h.load_average()}",
                        file=sys.stderr,
                    )
        # Why a configured GPU was not used: the selector's warnings say it.
        warnings = [
            line for line in log.read_text().splitlines() if "WARN" in line or "ERROR" in line
        ]
        if any(run["device_fallback"] != "none" for run in runs) and warnings:
            print(f"[{tag}] selector log:", *warnings[-5:], sep="\n  ", file=sys.stderr)
    timed = runs[1:]
    return dict(
        label=tag,
        config=config_text,
        first=runs[0],
        requests=timed,
        median_seconds=statistics.median(x["seconds"] for x in timed),
        best_seconds=min(x["seconds"] for x in timed),
        median_compute_seconds=statistics.median(x["timings"]["compute"] for x in timed),
        median_decode_seconds=statistics.median(x["timings"]["decode"] for x in timed),
    )


def main() -> None:
    """Run the GPU and CPU selectors on one workload and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workload", choices=("w1", "w2"), default="w1")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cpu-repeats", type=int, default=2)
    ap.add_argument("--tf32", action="store_true", help="also a selector with TF32 products")
    ap.add_argument("--binary", type=Path, default=h.DEFAULT_BINARY)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    shape = e2e.SHAPES[args.workload]
    out = args.out or h.ROOT / f"benches/results/gpu_e2e_{args.workload}.json"
    cores = os.cpu_count() or 1
    runs = [
        serve_and_time(args.binary, '[engine]\ndevice = "cuda"\n', shape, args.repeats, "gpu-f32")
    ]
    # The same GPU selector with two cores for its host work (validation, κ): how much of the
    # end-to-end time the host's share is.
    runs.append(
        serve_and_time(
            args.binary,
            '[engine]\ndevice = "cuda"\nthreads = 2\n',
            shape,
            args.repeats,
            "gpu-f32-2-threads",
        )
    )
    if args.tf32:
        runs.append(
            serve_and_time(
                args.binary,
                '[engine]\ndevice = "cuda"\ngpu_precision = "tf32"\n',
                shape,
                args.repeats,
                "gpu-tf32",
            )
        )
    runs.append(
        serve_and_time(
            args.binary,
            f"[engine]\nthreads = {cores}\n",
            shape,
            args.cpu_repeats,
            f"cpu-{cores}-threads",
        )
    )
    cpu = runs[-1]
    for run in runs:
        ref = cpu["requests"][0]["scores"]
        got = run["requests"][0]["scores"]
        top = max(abs(s) for s in ref.values())
        run["same_picks_as_cpu"] = run["requests"][0]["picks"] == cpu["requests"][0]["picks"]
        run["max_relative_score_difference_vs_cpu"] = max(
            abs(got[t] - s) / max(abs(s), 1e-3 * top) for t, s in ref.items()
        )
        run["speedup_vs_cpu"] = cpu["median_seconds"] / run["median_seconds"]
    doc = dict(
        benchmark=f"gpu_e2e_{args.workload}",
        command=" ".join(["python", "benches/gpu_e2e.py", *sys.argv[1:]]),
        shape=shape,
        machine=h.machine(),
        gpu=os.environ.get("AMF_GPU_NAME", ""),
        load_average_end=h.load_average(),
        runs=runs,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\n### {doc['benchmark']} ({cores} CPU cores; load {doc['load_average_end']})\n")
    print(
        "| selector | first request (s) | median (s) | best (s) | median compute (s) "
        "| device | speed-up vs CPU | same picks | max score diff |"
    )
    print("|---|---:|---:|---:|---:|---|---:|---|---:|")
    for run in runs:
        first = run["requests"][0]
        print(
            f"| {run['label']} | {run['first']['seconds']:.4f} | {run['median_seconds']:.4f} | "
            f"{run['best_seconds']:.4f} | {run['median_compute_seconds']:.4f} | "
            f"{first['device']} ({first['cross_precision']}) | {run['speedup_vs_cpu']:.1f}x | "
            f"{run['same_picks_as_cpu']} | {run['max_relative_score_difference_vs_cpu']:.1e} |"
        )
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
