"""The generic embedder on LeRobot 0.6.1's real policy modules (random weights, built offline).

Not the LeRobot adapters (``amf_selector.lerobot`` builds on this): a check that the core's
hook-and-gradient mechanism is exact on the layers those adapters embed. ACT's
``model.action_head`` (an ``nn.Linear`` applied to the decoder's ``(n, chunk, D)`` output) with
ACT's masked L1 over the action chunk, and Diffusion Policy's U-Net final 1x1 ``Conv1d`` with a
callable denoising MSE at fixed per-row noise, both against per-sample ``torch.autograd.grad``
of the same loss. LeRobot's modules make float32 tensors inside their forward (they do not run
in float64), so the reference here is float32, one row at a time; the float64 proofs of every
label x loss x path are in ``test_embedder.py``.
"""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing may be downloaded

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.act.configuration_act import ACTConfig  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402

from amf_selector.torch import L1, Embedder  # noqa: E402
from policies import assert_gram_close  # noqa: E402

N, STATE, ENV, ACTIONS = 9, 6, 10, 4


def _features() -> dict[str, PolicyFeature]:
    return {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,)),
        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV,)),
    }


def _per_sample(loss_of_row, params: list[torch.Tensor]) -> torch.Tensor:
    """One autograd.grad per row, in float32 (see the module docstring)."""
    rows = []
    for i in range(N):
        grads = torch.autograd.grad(loss_of_row(i), params)
        rows.append(torch.cat([g.reshape(-1) for g in grads]))
    return torch.stack(rows)


@pytest.mark.parametrize("method", ["closed_form", "vmap_grad"])
def test_act_action_head_with_acts_own_l1(method):
    torch.manual_seed(0)
    cfg = ACTConfig(
        input_features=_features(),
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTIONS,))},
        chunk_size=6,
        n_action_steps=6,
        dim_model=32,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        pretrained_backbone_weights=None,
    )
    policy = ACTPolicy(cfg).eval()  # eval: the VAE latent is fixed at zero
    g = torch.Generator().manual_seed(1)
    batch = {
        "observation.state": torch.randn(N, STATE, generator=g),
        "observation.environment_state": torch.randn(N, ENV, generator=g),
        "action": torch.randn(N, 6, ACTIONS, generator=g),
        "action_is_pad": torch.rand(N, 6, generator=g) < 0.3,
    }
    embedder = Embedder(
        policy.model,
        "action_head",
        loss=L1(reduction="mean"),
        label="demo",
        method=method,
        output=lambda returned: returned[0],
        chunk_rows=4,
    )
    emb = embedder(batch, actions=batch["action"], mask=~batch["action_is_pad"])

    def act_loss(i: int) -> torch.Tensor:  # ACT's reconstruction loss, as modeling_act writes it
        row = {k: v[i : i + 1] for k, v in batch.items()}
        actions_hat, _ = policy.model(row)
        l1 = torch.nn.functional.l1_loss(row["action"], actions_hat, reduction="none")
        return (l1 * ~row["action_is_pad"].unsqueeze(-1)).mean()

    ref = _per_sample(act_loss, list(policy.model.action_head.parameters()))
    assert emb.shape == (N, ACTIONS * (32 + 1))
    assert_gram_close(emb, ref.numpy())


def test_diffusion_unet_final_conv_with_a_callable_loss():
    torch.manual_seed(0)
    cfg = DiffusionConfig(
        input_features=_features(),
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTIONS,))},
        horizon=8,
        n_action_steps=4,
        n_obs_steps=2,
        down_dims=(16, 32),
        pretrained_backbone_weights=None,
    )
    unet = DiffusionPolicy(cfg).eval().diffusion.unet

    class Denoise(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.unet = unet

        def forward(self, noisy, timesteps, cond):
            return self.unet(noisy, timesteps, global_cond=cond)

    model = Denoise()
    g = torch.Generator().manual_seed(2)
    noisy = torch.randn(N, 8, ACTIONS, generator=g)
    timesteps = torch.randint(0, 100, (N,), generator=g)
    cond = torch.randn(N, (STATE + ENV) * 2, generator=g)
    noise = torch.randn(N, 8, ACTIONS, generator=g)

    def denoising_mse(predicted, target):
        return ((predicted - target) ** 2).mean(dim=(1, 2))

    embedder = Embedder(model, "unet.final_conv.1", loss=denoising_mse, chunk_rows=4)
    assert embedder.method == "vmap_grad"
    emb = embedder(noisy, timesteps, cond, actions=noise)

    def loss(i: int) -> torch.Tensor:
        s = slice(i, i + 1)
        return denoising_mse(model(noisy[s], timesteps[s], cond[s]), noise[s]).sum()

    ref = _per_sample(loss, list(unet.final_conv[1].parameters()))
    assert_gram_close(emb, ref.numpy())
