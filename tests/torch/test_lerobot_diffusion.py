"""``DiffusionEmbedder`` on LeRobot 0.6.1's real DiffusionPolicy, against its own loss.

The reference for row ``r`` is ``mean_k policy.forward(one_row)[0]`` with LeRobot's own
``torch.randn`` / ``torch.randint`` draws inside ``compute_loss`` replaced by the embedder's
``(eps_rk, t_rk)``, differentiated w.r.t. the U-Net's final 1x1 convolution by
``torch.autograd.grad``: so the noising, the target, the mask and the mean are LeRobot's code,
not ours. The draws are checked on their own (stratified, standard normal, independent of the
chunking), and the ELBO against the DDPM posterior KL written out in float64 numpy.
"""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
import torch

from amf_selector.lerobot import DiffusionEmbedder
from lerobot_policies import (
    ACTIONS,
    HORIZON,
    diffusion_batch,
    diffusion_policy,
    per_sample_gradients,
    row,
)
from policies import assert_gram_close

N, K = 7, 3


def _lerobots_loss(policy, batch, eps, t):
    """``loss(r) = mean_k policy.forward(row r)`` at the given draws (LeRobot's own code)."""

    def loss(i: int) -> torch.Tensor:
        total = torch.zeros(())
        for k in range(eps.shape[1]):
            with (
                mock.patch("torch.randn", return_value=eps[i : i + 1, k]),
                mock.patch("torch.randint", return_value=t[i : i + 1, k]),
            ):
                value, _ = policy.forward(row(batch, i))
            total = total + value / eps.shape[1]
        return total

    return loss


@pytest.mark.parametrize(
    ("prediction", "mask_padding", "images"),
    [("epsilon", False, False), ("sample", True, False), ("epsilon", True, True)],
    ids=["epsilon", "sample-masked", "epsilon-masked-camera"],
)
def test_embedding_is_the_gradient_of_lerobots_denoising_loss(prediction, mask_padding, images):
    policy = diffusion_policy(
        seed=1, images=images, prediction_type=prediction, do_mask_loss_for_padding=mask_padding
    )
    batch = diffusion_batch(N, images=images)
    embedder = DiffusionEmbedder(policy, timesteps_per_row=K, chunk_rows=3)  # several chunks
    emb = embedder(batch, seed=5)
    eps, t = embedder.draws(N, seed=5)
    head = list(policy.diffusion.unet.final_conv[1].parameters())
    ref = per_sample_gradients(_lerobots_loss(policy, batch, eps, t), head, N)
    assert emb.shape == (N, ACTIONS * (16 + 1)) == (N, embedder.dim())
    if mask_padding:
        assert torch.count_nonzero(emb[0]) == 0  # row 0 is all padding: LeRobot's loss is 0
    assert_gram_close(emb, ref.numpy())


def test_draws_are_stratified_normal_and_independent_of_the_chunking():
    policy = diffusion_policy(seed=2)
    embedder = DiffusionEmbedder(policy, timesteps_per_row=8)
    eps, t = embedder.draws(4000, seed=9)
    T = embedder.n_timesteps
    assert eps.shape == (4000, 8, HORIZON, ACTIONS) and t.shape == (4000, 8)
    for k in range(8):  # stratum k of [0, T): one timestep each
        assert int(t[:, k].min()) >= k * T // 8 and int(t[:, k].max()) < -(-(k + 1) * T // 8)
    counts = torch.bincount(t.flatten(), minlength=T).double()
    assert float(counts.min()) > 0  # every timestep drawn; uniform within ~6 sigma overall
    assert float((counts - counts.mean()).abs().max()) < 6 * float(counts.mean()) ** 0.5
    assert abs(float(eps.mean())) < 0.01 and abs(float(eps.std()) - 1.0) < 0.01
    tail_eps, tail_t = embedder.draws(10, seed=9, row_offset=3990)
    assert torch.equal(tail_eps, eps[3990:]) and torch.equal(tail_t, t[3990:])
    other, _ = embedder.draws(10, seed=10, row_offset=3990)
    assert not torch.equal(other, tail_eps)

    batch = diffusion_batch(9, seed=3)
    whole = DiffusionEmbedder(policy, timesteps_per_row=2, chunk_rows=16)(batch, seed=4)
    split = DiffusionEmbedder(policy, timesteps_per_row=2, chunk_rows=2)
    tail = split({k: v[5:] for k, v in batch.items()}, seed=4, row_offset=5)
    out = np.empty((5, split.dim()), np.float32)
    split.write({k: v[:5] for k, v in batch.items()}, out=out, seed=4)
    atol = 1e-5 * float(whole.abs().max())  # other chunk sizes: other GEMM shapes, rounding
    np.testing.assert_allclose(out, whole[:5].numpy(), rtol=1e-5, atol=atol)
    np.testing.assert_allclose(tail.numpy(), whole[5:].numpy(), rtol=1e-5, atol=atol)


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_elbo_is_minus_the_sum_of_ddpm_posterior_kls(prediction):
    # 10 timesteps, K = T: every timestep exactly once per row, so the estimate is the full sum.
    policy = diffusion_policy(seed=3, num_train_timesteps=10, prediction_type=prediction)
    embedder = DiffusionEmbedder(policy, timesteps_per_row=10)
    batch = diffusion_batch(4, seed=6)
    got = embedder.elbo(batch, seed=2).numpy()
    eps, t = embedder.draws(4, seed=2)
    assert t.tolist() == [list(range(10))] * 4

    betas = policy.diffusion.noise_scheduler.betas.double().numpy()
    alphas = 1.0 - betas
    abar = np.cumprod(alphas)
    x0 = batch["action"].double().numpy()
    with torch.no_grad():
        cond = policy.diffusion._prepare_global_conditioning(
            {k: v for k, v in batch.items() if k.startswith("observation.")}
        )
    ref = np.zeros(4)
    for i in range(4):
        for s in range(10):
            e = eps[i, s].double().numpy()
            xt = np.sqrt(abar[s]) * x0[i] + np.sqrt(1.0 - abar[s]) * e
            with torch.no_grad():
                out = (
                    policy.diffusion.unet(
                        torch.from_numpy(xt[None]).float(),
                        torch.tensor([s]),
                        global_cond=cond[i : i + 1],
                    )[0]
                    .double()
                    .numpy()
                )
            eps_hat = (
                out
                if prediction == "epsilon"
                else (xt - np.sqrt(abar[s]) * out) / np.sqrt(1.0 - abar[s])
            )
            # DDPM's reverse mean from the predicted noise, and q's posterior mean / variance.
            mu_theta = (xt - betas[s] / np.sqrt(1.0 - abar[s]) * eps_hat) / np.sqrt(alphas[s])
            if s == 0:  # the decoder term -log N(x0; mu_theta, beta_0), constants dropped
                ref[i] -= np.sum((x0[i] - mu_theta) ** 2) / (2.0 * betas[0])
                continue
            abar_prev = abar[s - 1]
            mu_q = (np.sqrt(abar_prev) * betas[s] / (1 - abar[s])) * x0[i] + (
                np.sqrt(alphas[s]) * (1 - abar_prev) / (1 - abar[s])
            ) * xt
            var_q = (1 - abar_prev) / (1 - abar[s]) * betas[s]  # = sigma_t^2 of the sampler
            ref[i] -= np.sum((mu_q - mu_theta) ** 2) / (2.0 * var_q)  # KL of equal variances
    np.testing.assert_allclose(got, ref, rtol=2e-4)
    np.testing.assert_allclose(embedder.log_prob(batch, seed=2).numpy(), got / HORIZON, rtol=1e-6)
