"""Small LeRobot 0.6.1 policies and batches for the adapter tests, built offline.

Real ``ACTPolicy`` / ``DiffusionPolicy`` classes from configs with random weights, built by
:mod:`amf_selector.lerobot.build` (``pretrained_backbone_weights=None``; ``HF_HUB_OFFLINE=1`` so
nothing can be downloaded), small enough for a few seconds on 2 cores; the image variants use
one small camera (3x32x32 for ACT, 3x64x64 for Diffusion) through the configs' real ResNet-18
backbone. The per-sample
reference is LeRobot's own loss, ``policy.forward(one_row_batch)``, differentiated by
``torch.autograd.grad``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing may be downloaded

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402

from amf_selector.lerobot import build  # noqa: E402

STATE, ENV, ACTIONS, CAMERA = 3, 5, 2, "observation.images.top"
IMAGE = (3, 32, 32)  # ACT's camera; Diffusion's spatial softmax needs a 2x2 feature map: 64x64
DIFFUSION_IMAGE = (3, 64, 64)
CHUNK = 5  # ACT chunk_size
HORIZON, OBS_STEPS = 8, 2  # Diffusion


def features(images: bool = False, image: tuple[int, ...] = IMAGE) -> dict[str, PolicyFeature]:
    """State and environment-state inputs (plus one camera)."""
    out = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,)),
        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV,)),
    }
    if images:
        out[CAMERA] = PolicyFeature(type=FeatureType.VISUAL, shape=image)
    return out


def action_feature() -> dict[str, PolicyFeature]:
    """Return the ``action`` output feature."""
    return {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTIONS,))}


def act_policy(seed: int = 0, images: bool = False, **overrides: Any) -> ACTPolicy:
    """Build a small ACT (one encoder and decoder layer, dim_model 16) in eval mode."""
    options: dict[str, Any] = {"chunk_size": CHUNK, "n_action_steps": CHUNK, **overrides}
    policy = build.act_policy(features(images), action_feature(), seed=seed, **options)
    _spread(policy.model.action_head, seed)
    return policy


def diffusion_policy(seed: int = 0, images: bool = False, **overrides: Any) -> DiffusionPolicy:
    """Build a small Diffusion Policy (U-Net down_dims (16, 32), horizon 8) in eval mode."""
    options: dict[str, Any] = {
        "horizon": HORIZON,
        "n_obs_steps": OBS_STEPS,
        "n_action_steps": 4,
        **overrides,
    }
    return build.diffusion_policy(
        features(images, DIFFUSION_IMAGE), action_feature(), seed=seed, **options
    )


def _spread(linear: torch.nn.Linear, seed: int) -> None:
    """Give ACT's action head weights of order 1, so predictions differ from row to row."""
    g = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():
        linear.weight.copy_(0.7 * torch.randn(linear.weight.shape, generator=g))
        linear.bias.copy_(0.3 * torch.randn(linear.bias.shape, generator=g))


def act_batch(n: int, seed: int = 1, images: bool = False) -> dict[str, torch.Tensor]:
    """Return a normalised ACT batch: states, chunk actions, padding at the ends of some rows."""
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.state": torch.randn(n, STATE, generator=g),
        "observation.environment_state": torch.randn(n, ENV, generator=g),
        "action": torch.randn(n, CHUNK, ACTIONS, generator=g),
        "action_is_pad": _end_padding(n, CHUNK, g),
    }
    if images:
        batch[CAMERA] = torch.randn(n, *IMAGE, generator=g)
    return batch


def diffusion_batch(n: int, seed: int = 2, images: bool = False) -> dict[str, torch.Tensor]:
    """Return a normalised Diffusion batch: ``n_obs_steps`` observations per row."""
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.state": torch.randn(n, OBS_STEPS, STATE, generator=g),
        "observation.environment_state": torch.randn(n, OBS_STEPS, ENV, generator=g),
        "action": torch.randn(n, HORIZON, ACTIONS, generator=g),
        "action_is_pad": _end_padding(n, HORIZON, g),
    }
    if images:
        batch[CAMERA] = torch.randn(n, OBS_STEPS, *DIFFUSION_IMAGE, generator=g)
    return batch


def _end_padding(n: int, chunk: int, g: torch.Generator) -> torch.Tensor:
    """``action_is_pad`` as a dataset makes it: the last steps of rows near an episode's end.

    Row 0 is fully padded (LeRobot's loss is 0 there), row 1 not at all.
    """
    valid = torch.randint(1, chunk + 1, (n,), generator=g)
    valid[0], valid[1] = 0, chunk
    return torch.arange(chunk)[None, :] >= valid[:, None]


def row(batch: dict[str, torch.Tensor], i: int) -> dict[str, torch.Tensor]:
    """Return the one-row batch ``i``."""
    return {key: value[i : i + 1] for key, value in batch.items()}


def per_sample_gradients(
    loss_of_row: Callable[[int], torch.Tensor], params: list[torch.Tensor], n: int
) -> torch.Tensor:
    """One ``torch.autograd.grad`` per row, flattened in the parameters' order (float32).

    LeRobot's modules build float32 tensors inside their forward, so they cannot run in
    float64; one row at a time in float32 is the reference (as in test_lerobot_heads.py).
    """
    rows = []
    for i in range(n):
        grads = torch.autograd.grad(loss_of_row(i), params)
        rows.append(torch.cat([g.reshape(-1) for g in grads]))
    return torch.stack(rows)
