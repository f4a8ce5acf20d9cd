"""Cost of sketched all-parameter embeddings of LeRobot's ACT and Diffusion Policy (defaults).

For each policy, built offline from its default configuration with random weights
(``pretrained_backbone_weights=None``; one 96 x 96 camera and a 14-D state for ACT, one
96 x 96 camera cropped to 84 x 84 and a 2-D state for Diffusion, as in LeRobot's ALOHA / PushT
set-ups), this times, side by side in one run:

* ``last``: the last-layer embedding (ACT's ``model.action_head`` with its masked L1;
  Diffusion's U-Net ``final_conv`` with the denoising MSE at fixed per-row noise and
  timestep), exact: today's default;
* ``all-k{k}``: the loss gradient w.r.t. every parameter, CountSketched to width k
  (``Embedder(params="all", sketch=k)``), for each ``--widths`` value;

reporting rows/s (median of ``--repeats`` timed calls after one warm-up), the parameter
count, ``max_grad_bytes`` and the plan it gives (rows at once, parameter groups), and on a GPU
the peak device memory. ``--selector`` also times the selector (``target/release/amf-selector``)
on random rows of the last-layer widths and of each k (compute seconds reported by the
selector, median of 3), the other half of the cost of wider embeddings.

    .venv-torch/bin/python benches/sketch_embeddings.py --selector \
        --out benches/results/sketch_embeddings_cpu.json
    python benches/sketch_embeddings.py --device cuda --rows 64 \
        --out benches/results/sketch_embeddings_gpu.json            # on a GPU machine

The JSON records the CPU model, the load average before and after, torch's version, threads
and the device name. Timings on a shared machine are noisy: compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing may be downloaded

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.act.configuration_act import ACTConfig  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402

import _harness as h  # noqa: E402
from amf_selector.torch import L1, Embedder  # noqa: E402

IMAGE = (3, 96, 96)


def _feature(kind: FeatureType, shape: tuple[int, ...]) -> PolicyFeature:
    return PolicyFeature(type=kind, shape=shape)


class DiffusionDenoiser(nn.Module):
    """Diffusion Policy's denoising step at a given noisy trajectory and timestep per row.

    ``compute_loss`` draws its noise and timestep inside; for deterministic embeddings they
    are drawn once per row outside and passed in, so the loss is a per-row function.
    """

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.diffusion = policy.diffusion

    def forward(self, batch: dict[str, torch.Tensor], noisy: torch.Tensor, timesteps: torch.Tensor):
        """Return the U-Net's prediction (the noise, for the default epsilon target)."""
        cond = self.diffusion._prepare_global_conditioning(batch)
        return self.diffusion.unet(noisy, timesteps, global_cond=cond)


def _denoising_mse(prediction: torch.Tensor, target: torch.Tensor, valid: torch.Tensor):
    err = (prediction - target) ** 2 * valid.unsqueeze(-1)
    return err.mean(dim=(1, 2))


def act_setup(n: int, device: torch.device, g: torch.Generator) -> dict[str, Any]:
    """ACT default (ResNet-18, 4+1 transformer layers of width 512, chunk 100) and a batch."""
    cfg = ACTConfig(
        input_features={
            "observation.state": _feature(FeatureType.STATE, (14,)),
            "observation.images.top": _feature(FeatureType.VISUAL, IMAGE),
        },
        output_features={"action": _feature(FeatureType.ACTION, (14,))},
        pretrained_backbone_weights=None,
    )
    policy = ACTPolicy(cfg).to(device).eval()
    chunk = cfg.chunk_size
    batch = {
        "observation.state": torch.randn(n, 14, generator=g).to(device),
        "observation.images": [torch.rand(n, *IMAGE, generator=g).to(device)],
    }
    actions = torch.randn(n, chunk, 14, generator=g).to(device)
    mask = torch.ones(n, chunk, dtype=torch.bool, device=device)
    common = {
        "loss": L1(reduction="mean"),
        "label": "demo",
        "output": lambda returned: returned[0],
    }
    return {
        "model": policy.model,
        "head": "action_head",
        "common": common,
        "inputs": (batch,),
        "call": {"actions": actions, "mask": mask},
    }


def diffusion_setup(n: int, device: torch.device, g: torch.Generator) -> dict[str, Any]:
    """Diffusion Policy default (U-Net down dims 512/1024/2048, ResNet-18) and a batch."""
    cfg = DiffusionConfig(
        input_features={
            "observation.state": _feature(FeatureType.STATE, (2,)),
            "observation.image": _feature(FeatureType.VISUAL, IMAGE),
        },
        output_features={"action": _feature(FeatureType.ACTION, (2,))},
        pretrained_backbone_weights=None,
    )
    policy = DiffusionPolicy(cfg).to(device).eval()
    steps, horizon = cfg.n_obs_steps, cfg.horizon
    batch = {
        "observation.state": torch.randn(n, steps, 2, generator=g).to(device),
        "observation.images": torch.rand(n, steps, 1, *IMAGE, generator=g).to(device),
    }
    timesteps = torch.randint(0, 100, (n,), generator=g).to(device)
    noisy = torch.randn(n, horizon, 2, generator=g).to(device)
    noise = torch.randn(n, horizon, 2, generator=g).to(device)
    valid = torch.ones(n, horizon, device=device)
    return {
        "model": DiffusionDenoiser(policy),
        "head": "diffusion.unet.final_conv.1",
        "common": {"loss": _denoising_mse},
        "inputs": (batch, noisy, timesteps),
        "call": {"actions": noise, "loss_inputs": {"valid": valid}},
    }


SETUPS = {"act": act_setup, "diffusion": diffusion_setup}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_embedder(
    embedder: Embedder, setup: dict[str, Any], repeats: int, device: torch.device
) -> dict[str, Any]:
    """Median seconds of ``embedder(*inputs)`` after a warm-up, and the peak device memory."""
    call = lambda: embedder(*setup["inputs"], **setup["call"])  # noqa: E731
    rows = call()
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        rows = call()
        _sync(device)
        times.append(time.perf_counter() - start)
    n = int(rows.shape[0])
    seconds = statistics.median(times)
    out: dict[str, Any] = {
        "rows": n,
        "dim": int(rows.shape[1]),
        "seconds": seconds,
        "rows_per_s": n / seconds,
        "times": times,
        "finite": bool(torch.isfinite(rows).all()),
    }
    if device.type == "cuda":
        out["peak_device_bytes"] = int(torch.cuda.max_memory_allocated(device))
    return out


def bench_policy(name: str, args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    """Time ``last`` and ``all-k`` for one policy."""
    g = torch.Generator().manual_seed(0)
    setup = SETUPS[name](args.rows, device, g)
    model = setup["model"]
    n_params = sum(p.numel() for p in model.parameters())
    result: dict[str, Any] = {"policy": name, "n_parameters": n_params, "runs": {}}
    last = Embedder(model, setup["head"], **setup["common"], chunk_rows=args.rows)
    result["last_dim"] = last.dim()
    result["runs"]["last"] = time_embedder(last, setup, args.repeats, device)
    print(f"{name}: last (d={last.dim():,}) {result['runs']['last']['rows_per_s']:,.1f} rows/s")
    for k in args.widths:
        embedder = Embedder(
            model,
            params="all",
            sketch=k,
            sketch_seed=1,
            **setup["common"],
            chunk_rows=args.rows,
            max_grad_bytes=args.max_grad_bytes,
        )
        plan = embedder._deep.plan
        run = time_embedder(embedder, setup, args.repeats, device)
        run.update(
            {
                "n_parameters": embedder.n_parameters,
                "max_grad_bytes": args.max_grad_bytes,
                "rows_at_once": plan.rows,
                "parameter_groups": len(plan.groups),
                "gradient_bytes_at_once": plan.peak_bytes,
            }
        )
        result["runs"][f"all-k{k}"] = run
        print(
            f"{name}: all {embedder.n_parameters:,} parameters -> k={k:,}: "
            f"{run['rows_per_s']:,.2f} rows/s ({plan.rows} rows x {len(plan.groups)} groups)"
        )
    return result


def bench_selector(widths: list[int], args: argparse.Namespace) -> dict[str, Any]:
    """Selector compute seconds on random rows of each width (same N, R, n_D)."""
    import amf_selector

    n, r, n_d, tasks = args.selector_targets, args.selector_candidates, args.selector_demos, 16
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {"n_targets": n, "n_candidates": r, "n_conditioning": n_d, "runs": {}}
    blocks = np.repeat(np.arange(4 * tasks), r // (4 * tasks)).astype(np.uint32)
    with h.Selector(Path(args.selector_bin), "sketch-bench") as selector:
        with amf_selector.Client(selector.instance, timeout=600.0) as client:
            for d in widths:
                computes = []
                for _ in range(3):
                    ranking = client.rank(
                        targets=rng.normal(size=(n, d)).astype(np.float32),
                        candidates=rng.normal(size=(len(blocks), d)).astype(np.float32),
                        conditioning=rng.normal(size=(n_d, d)).astype(np.float32),
                        candidate_block=blocks,
                        block_task=np.repeat(np.arange(tasks), 4).astype(np.uint32),
                        batch_size=4,
                    )
                    computes.append(ranking.timings["compute"])
                out["runs"][str(d)] = {"compute_seconds": statistics.median(computes)}
                print(f"selector d={d:,}: {statistics.median(computes) * 1e3:.1f} ms compute")
    return out


def main() -> int:
    """Command-line entry point."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--policies", default="act,diffusion")
    p.add_argument("--widths", default="1024,8192", help="sketch widths k")
    p.add_argument("--rows", type=int, default=4, help="rows per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-grad-bytes", type=int, default=2**30)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--selector", action="store_true", help="also time the selector")
    p.add_argument("--selector-bin", default=str(h.DEFAULT_BINARY))
    p.add_argument("--selector-targets", type=int, default=4096)
    p.add_argument("--selector-candidates", type=int, default=1024)
    p.add_argument("--selector-demos", type=int, default=256)
    p.add_argument(
        "--selector-dims",
        default="",
        help="more row widths to time the selector on (e.g. another policy's last layer)",
    )
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    args.widths = [int(w) for w in args.widths.split(",") if w]
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    record: dict[str, Any] = {
        "machine": h.machine(),
        "load_average_before": h.load_average(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "rows_per_call": args.rows,
        "policies": [],
    }
    start = time.perf_counter()
    for name in args.policies.split(","):
        record["policies"].append(bench_policy(name.strip(), args, device))
    if args.selector:
        lasts = [pol["last_dim"] for pol in record["policies"]]
        extra = [int(d) for d in args.selector_dims.split(",") if d]
        record["selector"] = bench_selector(sorted({*lasts, *args.widths, *extra}), args)
    record["load_average_after"] = h.load_average()
    record["seconds"] = time.perf_counter() - start
    text = json.dumps(record, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
