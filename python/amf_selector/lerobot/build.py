"""Small LeRobot 0.6.1 policies built offline from a config: random weights, nothing downloaded.

:func:`act_policy` and :func:`diffusion_policy` build the real ``ACTPolicy`` / ``DiffusionPolicy``
classes from a config, with random initial weights and no pre-trained vision backbone
(``pretrained_backbone_weights=None``; ``HF_HUB_OFFLINE=1`` is set on import, so nothing can be
fetched from the Hugging Face Hub). The defaults (:data:`SMALL_ACT`, :data:`SMALL_DIFFUSION`) are
sizes that train and embed in seconds on 2 CPU cores (the adapter tests use them); every other
config field can be passed as a keyword. :func:`state_features` gives the features of a policy on
a state vector and a task code (no camera), the layout of the Metaworld demo
(``amf_selector.demo.metaworld_lerobot``).
"""

from __future__ import annotations

import os
from typing import Any

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing may be downloaded

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.act.configuration_act import ACTConfig  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402

__all__ = [
    "SMALL_ACT",
    "SMALL_DIFFUSION",
    "act_policy",
    "diffusion_policy",
    "state_features",
]

#: ACT with one encoder and one decoder layer of width 16 (LeRobot's default: 512, 4 + 1 layers).
SMALL_ACT: dict[str, Any] = {
    "dim_model": 16,
    "n_heads": 2,
    "dim_feedforward": 32,
    "n_encoder_layers": 1,
    "n_decoder_layers": 1,
    "n_vae_encoder_layers": 1,
}
#: Diffusion Policy with a two-level U-Net of widths (16, 32) (LeRobot's: (512, 1024, 2048)).
SMALL_DIFFUSION: dict[str, Any] = {
    "down_dims": (16, 32),
    "diffusion_step_embed_dim": 16,
    "spatial_softmax_num_keypoints": 8,
}
_OFFLINE: dict[str, Any] = {"pretrained_backbone_weights": None, "device": "cpu"}


def state_features(
    state_dim: int, env_dim: int, action_dim: int
) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    """Input and output features of a policy on a state and an environment-state vector.

    Parameters
    ----------
    state_dim, env_dim, action_dim : int
        Sizes of ``observation.state`` (a robot state), ``observation.environment_state`` (for
        example a one-hot task code) and ``action``. LeRobot's ACT and Diffusion Policy need an
        image or an environment state besides the robot state.

    Returns
    -------
    inputs, outputs : dict of str to PolicyFeature
        The config's ``input_features`` and ``output_features``.
    """
    for name, value in (("state_dim", state_dim), ("env_dim", env_dim), ("action_dim", action_dim)):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1; got {value}")
    inputs = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(int(state_dim),)),
        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(int(env_dim),)),
    }
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(int(action_dim),))}
    return inputs, outputs


def act_policy(
    input_features: dict[str, PolicyFeature],
    output_features: dict[str, PolicyFeature],
    *,
    seed: int = 0,
    **options: Any,
) -> ACTPolicy:
    """Build an ``ACTPolicy`` from a config, random weights seeded by ``seed``, in eval mode.

    Parameters
    ----------
    input_features, output_features : dict of str to PolicyFeature
        The config's features.
    seed : int, optional
        ``torch.manual_seed`` before the weights are drawn.
    **options
        Any ``ACTConfig`` field; :data:`SMALL_ACT` fills the sizes not given,
        ``pretrained_backbone_weights`` defaults to ``None`` and ``device`` to ``"cpu"``.
    """
    return _build(ACTPolicy, ACTConfig, SMALL_ACT, input_features, output_features, seed, options)


def diffusion_policy(
    input_features: dict[str, PolicyFeature],
    output_features: dict[str, PolicyFeature],
    *,
    seed: int = 0,
    **options: Any,
) -> DiffusionPolicy:
    """Build a ``DiffusionPolicy`` from a config, random weights seeded by ``seed``, in eval mode.

    Parameters
    ----------
    input_features, output_features : dict of str to PolicyFeature
        The config's features.
    seed : int, optional
        ``torch.manual_seed`` before the weights are drawn.
    **options
        Any ``DiffusionConfig`` field; :data:`SMALL_DIFFUSION` fills the sizes not given,
        ``pretrained_backbone_weights`` defaults to ``None`` and ``device`` to ``"cpu"``.
    """
    return _build(
        DiffusionPolicy,
        DiffusionConfig,
        SMALL_DIFFUSION,
        input_features,
        output_features,
        seed,
        options,
    )


def _build(
    policy_cls: Any,
    config_cls: Any,
    sizes: dict[str, Any],
    input_features: dict[str, PolicyFeature],
    output_features: dict[str, PolicyFeature],
    seed: int,
    options: dict[str, Any],
) -> Any:
    """Seed torch, build ``config_cls`` from ``sizes``, the offline defaults and ``options``."""
    torch.manual_seed(int(seed))
    config = config_cls(
        input_features=input_features,
        output_features=output_features,
        **{**sizes, **_OFFLINE, **options},
    )
    return policy_cls(config).eval()
