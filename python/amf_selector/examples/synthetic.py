"""Rank a synthetic multi-task request against a running selector.

Ten tasks live in overlapping subspaces of a 256-dimensional embedding space. Some tasks were
already demonstrated a lot (many conditioning rows), some a little, some never; the selector
should rank the least covered tasks first and spread a batch over them.

Start a selector first::

    amf-selector serve --instance demo
    python -m amf_selector.examples.synthetic --instance demo
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

import amf_selector


def synthetic_request(
    *,
    n_tasks: int = 10,
    dim: int = 256,
    targets_per_task: int = 300,
    blocks_per_task: int = 4,
    rows_per_block: int = 20,
    seed: int = 0,
) -> tuple[dict[str, Any], np.ndarray]:
    """Build the arrays of a multi-task ``rank`` request.

    Parameters
    ----------
    n_tasks : int, optional
        Number of tasks T.
    dim : int, optional
        Embedding dimension d.
    targets_per_task : int, optional
        Target rows per task (N = T * targets_per_task).
    blocks_per_task : int, optional
        Candidate proxy blocks per task (K = T * blocks_per_task).
    rows_per_block : int, optional
        Rows of each block.
    seed : int, optional
        Random seed.

    Returns
    -------
    arrays : dict of str to numpy.ndarray
        Keyword arrays for :meth:`amf_selector.Client.rank`.
    demos : numpy.ndarray of int
        Demonstrations already collected per task (conditioning rows come from them).
    """
    rng = np.random.default_rng(seed)
    # Each task spans a random 16-dimensional subspace; neighbouring tasks share directions.
    basis = rng.normal(size=(n_tasks + 3, 16, dim)) / np.sqrt(dim)

    def states(task: int, n: int) -> np.ndarray:
        mix = basis[task] + 0.5 * basis[task + 1] + 0.25 * basis[task + 3]
        return (rng.normal(size=(n, 16)) @ mix).astype(np.float32)

    demos = rng.choice([0, 0, 1, 2, 5, 10], size=n_tasks)  # unequal coverage
    targets = np.concatenate([states(c, targets_per_task) for c in range(n_tasks)])
    target_tasks = np.repeat(np.arange(n_tasks, dtype=np.uint32), targets_per_task)
    conditioning = np.concatenate(
        [states(c, 15 * int(demos[c])) for c in range(n_tasks)] + [np.zeros((0, dim), np.float32)]
    )
    n_blocks = n_tasks * blocks_per_task
    candidates = np.concatenate(
        [states(k // blocks_per_task, rows_per_block) for k in range(n_blocks)]
    )
    arrays = {
        "targets": targets,
        "target_tasks": target_tasks,
        "conditioning": conditioning,
        "candidates": candidates,
        "candidate_block": np.repeat(np.arange(n_blocks, dtype=np.uint32), rows_per_block),
        "block_task": np.repeat(np.arange(n_tasks, dtype=np.uint32), blocks_per_task),
        "block_weight": rng.uniform(0.5, 1.5, size=n_blocks).astype(np.float32),
        "task_counts": demos.astype(np.uint32),
    }
    return arrays, demos


def main(argv: list[str] | None = None) -> int:
    """Send the synthetic request and print the ranking table and the picks."""
    parser = argparse.ArgumentParser(
        prog="python -m amf_selector.examples.synthetic",
        description="Rank a synthetic 10-task request against `amf-selector serve`.",
    )
    parser.add_argument("--instance", default="default", help="selector instance name")
    parser.add_argument("--objective", default="amf", help="amf, vtl, uncertainty, ...")
    parser.add_argument("--batch-size", type=int, default=5, help="number of picks B")
    parser.add_argument("--dim", type=int, default=256, help="embedding dimension d")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the data")
    parser.add_argument("--connect-timeout", type=float, default=5.0, help="seconds")
    args = parser.parse_args(argv)

    arrays, demos = synthetic_request(dim=args.dim, seed=args.seed)
    n_rows = {k: v.shape[0] for k, v in arrays.items() if v.ndim == 2}
    print(f"request: {n_rows}, d={args.dim}, demonstrations per task so far: {demos.tolist()}")
    try:
        client = amf_selector.Client(args.instance, connect_timeout=args.connect_timeout)
    except amf_selector.SelectorNotRunning as err:
        print(err, file=sys.stderr)
        return 1
    with client:
        ranking = client.rank(**arrays, objective=args.objective, batch_size=args.batch_size)
    print(ranking.summary())
    print(f"best task: {ranking.best}; request next: {ranking.picks.tolist()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
