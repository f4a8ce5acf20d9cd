"""Throughput of torch last-layer embeddings: closed form vs vmap(grad) vs a per-sample loop.

The policy is the JAX side's reference size: a 20 -> 256 -> 256 tanh MLP torso with a Gaussian
head, either a mean ``nn.Linear(256, 4)`` with a state-independent log std (d = 1,028, the JAX
bench's dimension) or one ``nn.Linear(256, 8)`` giving ``[mean | log_std]`` (d = 2,056). For
each head, label and batch size it times, side by side in one run:

* ``closed_form``: ``Embedder(..., method="closed_form")(obs)`` (tensor on the device);
* ``vmap_grad``: the same with ``method="vmap_grad"`` (torch.func over the head);
* ``write``: ``Embedder.write`` of the closed form into a preallocated float32 numpy array in
  chunks of ``--chunk-rows`` (what a producer pays to fill a loaned request);
* ``autograd_loop``: one ``torch.autograd.grad`` per state (the naive baseline), on the first
  ``--loop-rows`` rows, reported as rows/s.

Median of ``--repeats`` runs after one warm-up; the JSON (stdout, and ``--out``) records the
CPU model, the load average before and after, the torch version and thread count. Timings on a
shared machine are noisy: compare the ratios of one run.

    .venv-torch/bin/python benches/torch_embeddings.py \
        --out benches/results/torch_embeddings_cpu.json
    python benches/torch_embeddings.py --device cuda --out torch_embeddings_gpu.json   # on a GPU
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as h  # noqa: E402
from amf_selector.torch import Embedder, GaussianNLL  # noqa: E402

OBS, HIDDEN, ACTIONS = 20, 256, 4


class PairMLP(nn.Module):
    """Tanh MLP torso, mean head, state-independent log std: returns ``(mean, log_std)``."""

    def __init__(self) -> None:
        super().__init__()
        self.torso = nn.Sequential(
            nn.Linear(OBS, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, HIDDEN), nn.Tanh()
        )
        self.mean = nn.Linear(HIDDEN, ACTIONS)
        self.log_std = nn.Parameter(torch.full((ACTIONS,), -0.5))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std of the Gaussian policy."""
        return self.mean(self.torso(obs)), self.log_std


def split_mlp() -> nn.Module:
    """Return the same torso with one ``Linear(256, 2 * A)`` head: ``[mean | log_std]``."""
    return nn.Sequential(
        nn.Linear(OBS, HIDDEN),
        nn.Tanh(),
        nn.Linear(HIDDEN, HIDDEN),
        nn.Tanh(),
        nn.Linear(HIDDEN, 2 * ACTIONS),
    )


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_seconds(fn: Any, repeats: int, device: torch.device) -> float:
    fn()  # warm-up (vmap tracing, allocator)
    _sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _loop_rate(model: nn.Module, head: nn.Module, obs: torch.Tensor, rows: int) -> float:
    """Rows/s of one autograd.grad per state of the expected-label surrogate (the naive way)."""
    params = list(head.parameters())
    nll = GaussianNLL()
    t0 = time.perf_counter()
    for i in range(rows):
        mean, log_std = nll.terms(model(obs[i : i + 1]))
        surrogate = (mean / torch.exp(log_std).detach()).sum() + (2**0.5 * log_std).sum()
        torch.autograd.grad(surrogate, params, allow_unused=True)
    return rows / (time.perf_counter() - t0)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time every configuration; return the JSON document."""
    device = torch.device(args.device)
    torch.manual_seed(0)
    load_before = h.load_average()
    results = []
    heads = {"pair (d=1028)": (PairMLP(), "mean"), "split (d=2056)": (split_mlp(), "4")}
    for head_name, (model, head) in heads.items():
        model = model.to(device).eval()
        for label in args.labels:
            for n in args.rows:
                obs = torch.randn(n, OBS, device=device)
                kw: dict[str, Any] = {}
                if label == "sampled":
                    kw["seed"] = 1
                if label == "demo":
                    kw["actions"] = torch.randn(n, ACTIONS, device=device)
                closed = Embedder(model, head, label=label, method="closed_form", chunk_rows=n)
                vmapped = Embedder(model, head, label=label, method="vmap_grad", chunk_rows=n)
                chunked = Embedder(model, head, label=label, chunk_rows=args.chunk_rows)
                d = closed.dim()
                out = np.empty((n, d), np.float32)
                cases = {
                    "closed_form": partial(closed, obs, **kw),
                    "vmap_grad": partial(vmapped, obs, **kw),
                    "write": partial(chunked.write, obs, out=out, **kw),
                }
                times = {k: _median_seconds(f, args.repeats, device) for k, f in cases.items()}
                row: dict[str, Any] = {"head": head_name, "label": label, "rows": n, "dim": d}
                for key, seconds in times.items():
                    row[f"{key}_ms"] = round(1e3 * seconds, 3)
                    row[f"{key}_rows_per_s"] = round(n / seconds)
                row["vmap_over_closed"] = round(times["vmap_grad"] / times["closed_form"], 2)
                if label == "expected":
                    loop_rows = min(n, args.loop_rows)
                    loop = _loop_rate(model, closed.head, obs, loop_rows)
                    row["autograd_loop_rows_per_s"] = round(loop)
                    row["closed_over_loop_speedup"] = round(row["closed_form_rows_per_s"] / loop, 1)
                results.append(row)
                print(json.dumps(row), file=sys.stderr)
    return {
        "benchmark": "torch last-layer embeddings (benches/torch_embeddings.py)",
        "command": " ".join(sys.argv),
        "device": str(device)
        + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": h.machine(),
        "load_average_before": load_before,
        "load_average_after": h.load_average(),
        "repeats": args.repeats,
        "chunk_rows": args.chunk_rows,
        "results": results,
    }


def main() -> None:
    """Parse the options, run, print (and write) the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu", help="torch device (default cpu)")
    ap.add_argument("--rows", type=int, nargs="+", default=[4096], help="batch sizes")
    ap.add_argument(
        "--labels", nargs="+", default=["expected", "sampled", "demo"], help="labels to time"
    )
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per case (median)")
    ap.add_argument("--chunk-rows", type=int, default=1024, help="chunk size of the write case")
    ap.add_argument("--loop-rows", type=int, default=256, help="rows of the per-sample loop")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    doc = run(args)
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
