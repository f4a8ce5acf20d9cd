"""The cost model of a sharded ranking, from a ``benches/sharded.py`` result.

Per ranking, on P hosts, of the W1 request shape (R candidate rows, d, B picks) with N targets::

    T(P, N) = T_rep + c * N / P + (B + 2) * lambda(P)

* ``T_rep``: the work every shard repeats whatever its rows (the conditioning's factor, every
  candidate block's transform at every step), measured as one shard's compute with one target
  row;
* ``c``: seconds per target row of a shard's own work (the 2·R·d cross products per pick, the
  row's variance), measured as (a shard's compute − T_rep) / its rows; expressed also as the
  effective GEMM rate B·2·R·d / c, beside the float32 GEMM rate of torch on the same cores;
* ``lambda(P)``: one round of collectives (a 64-byte header all-gather and the K-gain
  all-reduce), measured at the run's P and scaled by log2(P) (tree or ring latency); a
  ranking has B greedy rounds plus the totals and the final check.

The pool's once-per-ranking gathers are not in the model (they depend on ``max_proxies``, see
docs/sharded.md). Run::

    python benches/sharded_model.py benches/results/sharded_2x1.json      # a markdown table
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

HOSTS = (8, 64, 512)
TARGETS = (10**6, 10**7, 10**8)


def model(result: dict[str, Any]) -> dict[str, Any]:
    """Fit the model's constants to ``result`` and predict."""
    w = result["workload"]
    p = result["ranks"]
    b = w["batch_size"]
    r_rows = w["blocks"] * w["rows"]
    d = w["d"]
    rows_per_rank = w["targets"] / p
    t_rep = result["replicated_compute_seconds"]
    computes = [
        sorted(rank["compute_seconds"])[len(rank["compute_seconds"]) // 2]
        for rank in result["per_rank"]
    ]
    shard = max(computes)
    c = max(shard - t_rep, 1e-12) / rows_per_rank
    lam = result["step_collectives_seconds"]
    lam_per_hop = lam / max(1.0, math.log2(p))
    rate = b * 2 * r_rows * d / c / 1e9
    table = []
    for n in TARGETS:
        for hosts in HOSTS:
            rounds = (b + 2) * lam_per_hop * math.log2(hosts)
            split = c * n / hosts
            total = t_rep + split + rounds
            table.append(
                {
                    "targets": n,
                    "hosts": hosts,
                    "seconds": total,
                    "replicated": t_rep,
                    "split": split,
                    "collectives": rounds,
                    "shard_bytes": n / hosts * d * 4,
                }
            )
    return {
        "source": result.get("command", ""),
        "ranks_measured": p,
        "threads_per_rank": result["threads_per_rank"],
        "replicated_seconds": t_rep,
        "seconds_per_target_row": c,
        "effective_gflops_per_rank": rate,
        "gemm_gflops_per_rank": result["gemm_gflops_per_rank"],
        "round_seconds": lam,
        "predictions": table,
    }


def markdown(m: dict[str, Any]) -> str:
    """Return the predictions as a markdown table."""
    lines = [
        f"Fitted on {m['ranks_measured']} ranks x {m['threads_per_rank']} threads: T_rep = "
        f"{m['replicated_seconds']:.3f} s, c = {m['seconds_per_target_row'] * 1e6:.2f} us per "
        f"target row ({m['effective_gflops_per_rank']:.0f} GFLOP/s effective; torch f32 GEMM "
        f"{m['gemm_gflops_per_rank']:.0f} GFLOP/s on the same threads), one round of "
        f"collectives {m['round_seconds'] * 1e3:.2f} ms.",
        "",
        "| targets | hosts | predicted s | replicated | own rows | collectives | rows per host |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in m["predictions"]:
        lines.append(
            f"| {row['targets']:.0e} | {row['hosts']} | {row['seconds']:.2f} | "
            f"{row['replicated']:.2f} | {row['split']:.2f} | {row['collectives'] * 1e3:.1f} ms | "
            f"{row['shard_bytes'] / 1e9:.1f} GB |"
        )
    return "\n".join(lines)


def main() -> None:
    """Print the model of one result file (and write it next to it with ``--json``)."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("result", type=Path, help="a sharded_<P>x<t>.json of benches/sharded.py")
    parser.add_argument("--json", action="store_true", help="also write <result>_model.json")
    args = parser.parse_args()
    m = model(json.loads(args.result.read_text()))
    print(markdown(m))
    if args.json:
        out = args.result.with_name(args.result.stem + "_model.json")
        out.write_text(json.dumps(m, indent=2) + "\n")
        print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
