"""The offline mode's cost beyond its compute: ``amf-selector rank`` on activeft's problem.

The request is activeft's problem of ``benches/activeft_comparison.py`` (10,000 one-row
candidate blocks, d = 512, 1,000 targets, ``vtl``, 10 picks, kernel x^T x', noise 0.01),
written by ``amf_selector.save_request`` (float32 rows, uint32 ids: 22.6 MB). Each run is a
fresh ``amf-selector rank --input request.npz --output ranking.json --timings`` process,
timed from spawn to exit; the process prints its own phases (``--timings``: reading the file
into the request payload, validation, compute, writing the JSON, and the total since it
entered ``main``). Beside them, in the same run, ``amf-selector --version`` processes give
the cost of starting and ending the process alone.

    beyond compute = process wall time - compute

split into process start and exit (wall - time in ``main``), reading, validation, writing and
the rest (configuration, argument parsing). Each process's CPU time (user + system, from
``getrusage``) is recorded beside its wall time: on a loaded machine the wall time is mostly
waiting, the CPU time is the work. With ``--baseline-binary`` (e.g. a build of an earlier
commit) its ``rank`` runs on the same file in the same loop, its compute taken from the
``timings`` of its JSON answer. Runs are interleaved (version, rank, baseline, version, ...)
so that load changes hit all alike. Run::

    .venv/bin/python benches/offline_rank.py --repeats 15   # -> benches/results/offline_rank.json
"""

from __future__ import annotations

import argparse
import json
import resource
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
import amf_selector  # noqa: E402
from activeft_comparison import BATCH, make_problem  # noqa: E402


def write_request(path: Path, seed: int) -> int:
    """Write activeft's problem as an offline request.

    Parameters
    ----------
    path : Path
        The ``.npz`` to write.
    seed : int
        Seed of the problem.

    Returns
    -------
    int
        Size of the file in bytes.
    """
    candidates, targets = make_problem(seed)
    n = candidates.shape[0]
    ids = np.arange(n, dtype=np.uint32)
    amf_selector.save_request(
        path,
        objective="vtl",
        noise_var=0.01,
        prior_var=1.0,
        normalize=False,
        batch_size=BATCH,
        n_tasks=n,
        targets=targets,
        candidates=candidates,
        candidate_block=ids,
        block_task=ids,
    )
    return path.stat().st_size


def children_cpu() -> float:
    """Return the CPU seconds (user + system) of this process's finished children."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(cmd: list[str]) -> tuple[float, float, str]:
    """Run ``cmd`` to completion and return its wall time, CPU time and stderr.

    Parameters
    ----------
    cmd : list of str
        The command.

    Returns
    -------
    tuple
        Seconds from spawn to exit, CPU seconds of the process, and its standard error text.
    """
    cpu = children_cpu()
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"{cmd[1]} failed ({proc.returncode}): {proc.stderr}")
    return wall, children_cpu() - cpu, proc.stderr


def phases_seconds(stderr: str) -> dict[str, float]:
    """Return the phases ``rank --timings`` printed (its last stderr line), in seconds.

    Parameters
    ----------
    stderr : str
        The process's standard error.

    Returns
    -------
    dict
        The line's keys (``read_us``, ``compute_us``, ...), values divided by 1e6.
    """
    phases = json.loads(stderr.strip().splitlines()[-1])
    return {k: v / 1e6 for k, v in phases.items()}


def main() -> None:
    """Run the interleaved processes, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", type=Path, default=h.DEFAULT_BINARY)
    ap.add_argument("--baseline-binary", type=Path, help="another amf-selector to compare")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=h.ROOT / "benches/results/offline_rank.json")
    args = ap.parse_args()

    load_start = h.load_average()
    runs: list[dict[str, float]] = []
    baseline: list[dict[str, float]] = []
    version_s: list[float] = []
    picks: list[int] = []
    baseline_picks: list[int] = []
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "request.npz"
        size = write_request(npz, args.seed)
        out = Path(tmp) / "ranking.json"
        rank = [str(args.binary), "rank", "--input", str(npz), "--output", str(out), "--timings"]
        base = None
        if args.baseline_binary is not None:
            # With --timings where the baseline has it (its phases beside this build's).
            base = [str(args.baseline_binary), *rank[1:]]
            try:
                timed(base)
            except SystemExit:
                base = base[:-1]
                timed(base)
        timed(rank)  # warm-up: the file and the binaries into the page cache
        for _ in range(args.repeats):
            version_s.append(timed([str(args.binary), "--version"])[0])
            wall, cpu, err = timed(rank)
            run = phases_seconds(err)
            run["wall"] = wall
            run["cpu"] = cpu
            run["beyond_compute"] = wall - run["compute_us"]
            runs.append(run)
            picks = json.loads(out.read_text())["picks"]
            if base is not None:
                b_wall, b_cpu, b_err = timed(base)
                answer = json.loads(out.read_text())
                b_compute = answer["timings"]["compute_us"] / 1e6
                b_run = {
                    "wall": b_wall,
                    "cpu": b_cpu,
                    "compute": b_compute,
                    "beyond_compute": b_wall - b_compute,
                }
                if base[-1] == "--timings":
                    b_phases = phases_seconds(b_err)
                    for key in ("read_us", "validate_us", "write_us", "main_us"):
                        b_run[key.removesuffix("_us")] = b_phases[key]
                baseline.append(b_run)
                baseline_picks = answer["picks"]
            print(
                f"  wall {wall * 1e3:.1f} ms, compute {run['compute_us'] * 1e3:.1f} ms, beyond "
                f"{run['beyond_compute'] * 1e3:.1f} ms (load {h.load_average()})",
                file=sys.stderr,
            )

    def med(key: str) -> float:
        return statistics.median(r[key] for r in runs)

    version = statistics.median(version_s)
    start_exit = statistics.median(r["wall"] - r["main_us"] for r in runs)
    rest = statistics.median(
        r["main_us"] - r["read_us"] - r["validate_us"] - r["compute_us"] - r["write_us"]
        for r in runs
    )
    summary = {
        "wall": med("wall"),
        "compute": med("compute_us"),
        "beyond_compute": med("beyond_compute"),
        "process_start_and_exit": start_exit,
        "read": med("read_us"),
        "validate": med("validate_us"),
        "write": med("write_us"),
        "rest_of_main": rest,
        "version_process": version,
        "cpu": med("cpu"),
    }
    base_summary = (
        {k: statistics.median(r[k] for r in baseline) for k in baseline[0]} if baseline else None
    )
    doc: dict[str, Any] = {
        "benchmark": "offline_rank",
        "command": "python benches/offline_rank.py " + " ".join(sys.argv[1:]),
        "request": {
            "problem": "activeft's (benches/activeft_comparison.py)",
            "objective": "vtl",
            "batch": BATCH,
            "file_bytes": size,
        },
        "machine": h.machine(),
        "load_average_start": load_start,
        "load_average_end": h.load_average(),
        "median_seconds": summary,
        "runs": runs,
        "version_seconds": version_s,
        "picks": picks,
        "baseline_binary": str(args.baseline_binary) if baseline else None,
        "baseline_median_seconds": base_summary,
        "baseline_runs": baseline,
        "baseline_picks": baseline_picks if baseline else None,
        "target_beyond_compute_seconds": 0.030,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")

    loads = f"load {load_start} -> {h.load_average()}"
    print(f"\n### amf-selector rank, {size / 1e6:.1f} MB npz ({loads})\n")
    print("| phase | median (ms) |")
    print("|---|---:|")
    for key, label in [
        ("wall", "process, spawn to exit"),
        ("compute", "compute (engine)"),
        ("beyond_compute", "**beyond compute**"),
        ("process_start_and_exit", "of which: process start and exit"),
        ("read", "of which: reading the npz into the payload"),
        ("validate", "of which: validation"),
        ("write", "of which: writing the JSON"),
        ("rest_of_main", "of which: configuration, arguments"),
        ("version_process", "`amf-selector --version`, spawn to exit"),
        ("cpu", "CPU time of the rank process (user + system)"),
    ]:
        print(f"| {label} | {summary[key] * 1e3:.1f} |")
    if base_summary is not None:
        print(f"\nbaseline {args.baseline_binary}:")
        for key in ("wall", "compute", "beyond_compute", "read", "validate", "write", "cpu"):
            if key in base_summary:
                print(f"| baseline {key} | {base_summary[key] * 1e3:.1f} |")
        if baseline_picks != picks:
            sys.exit("the baseline picked differently")


if __name__ == "__main__":
    main()
