"""Embedding rows/s of LeRobot 0.6.1's ACT and Diffusion Policy (default and small configs).

Real ``ACTPolicy`` / ``DiffusionPolicy`` built offline from configs with random weights (no
pre-trained backbone, nothing downloaded), on PushT-shaped inputs: a 2-d ``observation.state``,
a 2-d action and, for the default configs, one 3x96x96 camera through the configs' ResNet-18;
the small configs read a 16-d ``observation.environment_state`` instead of a camera.

=================  =======================================================================
``act-default``    ``ACTConfig()`` as shipped: dim_model 512, 4 encoder layers, 1 decoder
                   layer, chunk_size 100, ResNet-18; d = 2 * 513
``act-small``      dim_model 64, 4 heads, feed-forward 128, 2 encoder / 1 decoder layers,
                   chunk_size 10, no camera (the README example's policy); d = 2 * 65
``diffusion-       ``DiffusionConfig()`` as shipped: U-Net down_dims (512, 1024, 2048),
default``          horizon 64, n_obs_steps 2, 100 train timesteps, ResNet-18 per camera;
                   d = 2 * 513
``diffusion-       down_dims (32, 64), horizon 16 (n_action_steps 8), n_obs_steps 2, no
small``            camera; d = 2 * 33
=================  =======================================================================

For each, side by side in one run (median of ``--repeats`` after a warm-up): ``forward``, the
policy's plain inference pass on the batch without gradients (``predict_action_chunk`` for
ACT; for Diffusion one U-Net denoising step at ``K`` timesteps per row, i.e. the same U-Net
work as the embedding without the gradient); ``embed``, ``ACTEmbedder`` /
``DiffusionEmbedder`` (K = 8 and K = 1) returning a tensor; ``write``, the same chunked into a
preallocated float32 numpy array (what filling a loan costs); and the ratio embed / forward.
Rows/s count states (a Diffusion row is ``K`` U-Net passes).

It also measures how many timesteps per row Diffusion needs (the small config, with random
weights and after 300 training steps): the normalised Gram matrix (the kernel the selector
sees) at K = 1 ... 32 against K = 100 (every stratum of width 1), as a relative Frobenius error,
beside the error between two independent draws at the same K (the draw noise itself).

    .venv-torch/bin/python benches/lerobot_embeddings.py \
        --out benches/results/lerobot_embeddings_cpu.json
    python benches/lerobot_embeddings.py --device cuda --scale 16 --out lerobot_embeddings_gpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing may be downloaded

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.act.configuration_act import ACTConfig  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402

import _harness as h  # noqa: E402
from _torch_timing import median_seconds  # noqa: E402
from amf_selector.lerobot import ACTEmbedder, DiffusionEmbedder  # noqa: E402

STATE, ENV, ACTIONS, CAMERA, IMAGE = 2, 16, 2, "observation.images.top", (3, 96, 96)
#: Rows per timed call on the CPU (multiplied by --scale): each call takes about a second on
#: the 2-core machine when it is quiet.
ROWS = {"act-default": 16, "act-small": 1024, "diffusion-default": 2, "diffusion-small": 64}


def _features(camera: bool) -> dict[str, PolicyFeature]:
    feats = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,))}
    if camera:
        feats[CAMERA] = PolicyFeature(type=FeatureType.VISUAL, shape=IMAGE)
    else:
        feats["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(ENV,))
    return feats


def _action() -> dict[str, PolicyFeature]:
    return {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTIONS,))}


def build(name: str, device: torch.device) -> Any:
    """Build one of the four policies, in eval mode on ``device``."""
    common: dict[str, Any] = {
        "output_features": _action(),
        "pretrained_backbone_weights": None,
        "device": device.type,
    }
    if name == "act-default":
        policy = ACTPolicy(ACTConfig(input_features=_features(True), **common))
    elif name == "act-small":
        cfg = ACTConfig(
            input_features=_features(False),
            chunk_size=10,
            n_action_steps=10,
            dim_model=64,
            n_heads=4,
            dim_feedforward=128,
            n_encoder_layers=2,
            n_decoder_layers=1,
            **common,
        )
        policy = ACTPolicy(cfg)
    elif name == "diffusion-default":
        policy = DiffusionPolicy(DiffusionConfig(input_features=_features(True), **common))
    elif name == "diffusion-small":
        cfg = DiffusionConfig(
            input_features=_features(False),
            down_dims=(32, 64),
            horizon=16,
            n_action_steps=8,
            **common,
        )
        policy = DiffusionPolicy(cfg)
    else:
        raise ValueError(f"unknown policy {name!r}")
    return policy.to(device).eval()


def batch_for(policy: Any, n: int, device: torch.device, seed: int = 0) -> dict[str, torch.Tensor]:
    """Return a normalised random batch of ``n`` rows with the keys and shapes the policy reads."""
    g = torch.Generator().manual_seed(seed)
    cfg = policy.config
    steps = (cfg.n_obs_steps,) if isinstance(policy, DiffusionPolicy) else ()
    chunk = cfg.horizon if isinstance(policy, DiffusionPolicy) else cfg.chunk_size
    batch = {
        k: torch.randn(n, *steps, *ft.shape, generator=g) for k, ft in cfg.input_features.items()
    }
    batch["action"] = torch.randn(n, chunk, ACTIONS, generator=g)
    batch["action_is_pad"] = torch.zeros(n, chunk, dtype=torch.bool)
    return {k: v.to(device) for k, v in batch.items()}


def _diffusion_forward(embedder: DiffusionEmbedder, batch: dict[str, torch.Tensor]) -> Callable:
    """One denoising U-Net pass per (row, draw): the embedding's U-Net work without gradients."""

    @torch.no_grad()
    def forward() -> torch.Tensor:
        n = batch["action"].shape[0]
        for start in range(0, n, embedder.chunk_rows):
            chunk = {k: v[start : start + embedder.chunk_rows] for k, v in batch.items()}
            inputs, _, _, _ = embedder._denoising_inputs(chunk, 0, start)
            out = embedder.embedder.model(*inputs)
        return out

    return forward


def time_policy(name: str, args: argparse.Namespace, device: torch.device) -> list[dict]:
    """Time forward / embed / write of one policy; return one row per case."""
    torch.manual_seed(0)
    policy = build(name, device)
    n = max(1, ROWS[name] * args.scale)
    batch = batch_for(policy, n, device)
    rows_out: list[dict] = []
    if name.startswith("act"):
        cases: list[tuple[str, Any, Callable[[], Any]]] = []
        for label in ("expected", "demo"):
            embedder = ACTEmbedder(policy, label=label, chunk_rows=args.chunk_rows)
            forward = torch.no_grad()(lambda: policy.predict_action_chunk(batch))
            cases.append((label, embedder, forward))
    else:
        cases = []
        for k in (8, 1):
            embedder = DiffusionEmbedder(
                policy, timesteps_per_row=k, chunk_rows=max(1, args.chunk_rows // k)
            )
            cases.append((f"K={k}", embedder, _diffusion_forward(embedder, batch)))
    for label, embedder, forward in cases:
        d = embedder.dim()
        out = np.empty((n, d), np.float32)
        timed = {
            "forward": forward,
            "embed": lambda e=embedder: e(batch),
            "write": lambda e=embedder, out=out: e.write(batch, out=out),
        }
        seconds = {key: median_seconds(fn, args.repeats, device) for key, fn in timed.items()}
        row: dict[str, Any] = {"policy": name, "case": label, "rows": n, "dim": d}
        for key, s in seconds.items():
            row[f"{key}_s"] = round(s, 4)
            row[f"{key}_rows_per_s"] = float(f"{n / s:.3g}")
        row["embed_over_forward"] = round(seconds["embed"] / seconds["forward"], 2)
        row["params_millions"] = round(sum(p.numel() for p in policy.parameters()) / 1e6, 2)
        print(json.dumps(row), file=sys.stderr)
        rows_out.append(row)
    return rows_out


def _normalised_gram(emb: torch.Tensor) -> np.ndarray:
    e = emb.double().cpu().numpy()
    gram = e @ e.T
    return gram / np.mean(np.diag(gram))  # the selector's normalize: kappa = mean |phi|^2


def _train_on_a_smooth_task(policy: Any, steps: int, device: torch.device) -> float:
    """Fit the policy (LeRobot's own loss) to chunks that are a smooth function of the state."""
    g = torch.Generator().manual_seed(7)
    cfg = policy.config
    mix = torch.randn(STATE + ENV, ACTIONS, generator=g)
    ramp = torch.linspace(1.0, 0.5, cfg.horizon)[None, :, None]
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    policy.train()
    loss = torch.zeros(())
    for _ in range(steps):
        batch = batch_for(policy, 64, device, seed=int(torch.randint(0, 2**31, (1,), generator=g)))
        obs = torch.cat([batch["observation.state"], batch["observation.environment_state"]], -1)
        batch["action"] = (torch.tanh(obs[:, -1].cpu() @ mix)[:, None, :] * ramp).to(device)
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    return float(loss.detach())


def k_study(device: torch.device, train_steps: int, rows: int = 64) -> dict[str, Any]:
    """Gram-matrix error of K timesteps per row against K = T, and between two seeds.

    On the small Diffusion config twice: with its random initial weights, and after
    ``train_steps`` steps of LeRobot's own loss on a smooth state-to-chunk map (an untrained
    U-Net's output is unrelated to the noise, so its gradients are noisier than a trained
    one's).
    """
    out: dict[str, Any] = {"rows": rows, "train_steps": train_steps}
    for weights in ("random", "trained"):
        torch.manual_seed(0)
        policy = build("diffusion-small", device)
        if weights == "trained":
            out["final_training_loss"] = round(
                _train_on_a_smooth_task(policy, train_steps, device), 4
            )
        batch = batch_for(policy, rows, device, seed=1)
        t = int(policy.diffusion.noise_scheduler.config.num_train_timesteps)
        reference = _normalised_gram(DiffusionEmbedder(policy, timesteps_per_row=t)(batch, seed=0))
        norm = np.linalg.norm(reference)
        out["reference_K"] = t
        study: dict[str, Any] = {}
        for k in (1, 2, 4, 8, 16, 32):
            embedder = DiffusionEmbedder(policy, timesteps_per_row=k)
            first = _normalised_gram(embedder(batch, seed=1))
            second = _normalised_gram(embedder(batch, seed=2))
            study[str(k)] = {
                "gram_error_vs_reference": round(
                    float(np.linalg.norm(first - reference) / norm), 4
                ),
                "gram_error_between_seeds": round(float(np.linalg.norm(first - second) / norm), 4),
            }
            print(json.dumps({"k_study": weights, "K": k, **study[str(k)]}), file=sys.stderr)
        out[weights] = study
    return out


def main() -> None:
    """Parse the options, run, print (and write) the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu", help="torch device (default cpu)")
    ap.add_argument(
        "--policies", nargs="*", default=list(ROWS), choices=list(ROWS), help="which policies"
    )
    ap.add_argument("--scale", type=int, default=1, help="multiply every batch size by this")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per case (median)")
    ap.add_argument("--chunk-rows", type=int, default=256, help="rows per forward (embedders)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--no-k-study", action="store_true", help="skip the timesteps-per-row study")
    ap.add_argument("--k-study-train-steps", type=int, default=300, help="training steps")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    load_before = h.load_average()
    results = [row for name in args.policies for row in time_policy(name, args, device)]
    doc: dict[str, Any] = {
        "benchmark": "LeRobot ACT / Diffusion embeddings (benches/lerobot_embeddings.py)",
        "command": " ".join(sys.argv),
        "device": str(device)
        + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": h.machine(),
        "load_average_before": load_before,
        "results": results,
    }
    if not args.no_k_study:
        doc["timesteps_per_row_study"] = k_study(device, args.k_study_train_steps)
    doc["load_average_after"] = h.load_average()
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
