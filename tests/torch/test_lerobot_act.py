"""``ACTEmbedder`` on LeRobot 0.6.1's real ACTPolicy, against ACT's own loss through autograd.

* ``demo``: the per-sample gradient of ``policy.forward(one_row)[0]`` (ACT's masked L1, in eval
  mode so the latent is zero) w.r.t. ``model.action_head``, one ``autograd.grad`` per row;
* ``expected`` / ``sampled``: the gradient of the same masked mean with the L1 term replaced by
  its Fisher coefficient (1 per element) / evaluated at a chunk drawn from the Laplace around the
  prediction, written out here from the model's raw output;
* the log-likelihood against the Laplace density written in numpy, and ``laplace_scale``
  against the ``l1_loss`` that ``ACTPolicy.forward`` itself reports;
* batches straight from LeRobot's own pre-processor with dataset statistics.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.policies.factory import make_pre_post_processors

from amf_selector.lerobot import ACTEmbedder, episode_log_likelihoods, laplace_scale
from amf_selector.torch import row_noise
from lerobot_policies import (
    ACTIONS,
    CAMERA,
    CHUNK,
    ENV,
    STATE,
    act_batch,
    act_policy,
    per_sample_gradients,
    row,
)
from policies import assert_gram_close

N = 9


def _head_params(policy) -> list[torch.Tensor]:
    return list(policy.model.action_head.parameters())


def _valid_weights(batch: dict[str, torch.Tensor], i: int) -> torch.Tensor:
    """ACT's masked mean on a one-row batch: valid / (n_valid * action_dim), clamped."""
    valid = (~batch["action_is_pad"][i]).float()
    return valid / max(float(valid.sum()) * ACTIONS, 1.0)


@pytest.mark.parametrize("images", [False, True], ids=["state", "camera"])
def test_demo_is_the_gradient_of_acts_own_loss(images):
    policy = act_policy(seed=3, images=images)
    batch = act_batch(N, images=images)
    embedder = ACTEmbedder(policy, label="demo", chunk_rows=4)  # several chunks
    emb = embedder(batch)

    def acts_loss(i: int) -> torch.Tensor:
        loss, info = policy.forward(row(batch, i))  # the real class: masked L1, latent at 0
        assert "kld_loss" not in info  # eval mode: no VAE term
        return loss

    ref = per_sample_gradients(acts_loss, _head_params(policy), N)
    assert emb.shape == (N, ACTIONS * (16 + 1)) == (N, embedder.dim())
    assert torch.count_nonzero(emb[0]) == 0  # a fully padded row has loss 0
    assert_gram_close(emb, ref.numpy())


def test_expected_and_sampled_against_the_loss_written_out():
    policy = act_policy(seed=4)
    batch = act_batch(N, seed=5)
    expected = ACTEmbedder(policy)(batch)
    sampled = ACTEmbedder(policy, label="sampled")(batch, seed=11, row_offset=3)
    noise = row_noise(11, torch.arange(3, 3 + N), (CHUNK, ACTIONS), kind="laplace")

    def predicted(i: int) -> torch.Tensor:
        inputs = {k: v for k, v in row(batch, i).items() if k.startswith("observation.")}
        return policy.model(inputs)[0][0]  # (chunk, A), with grad

    def fisher(i: int) -> torch.Tensor:  # coefficient 1 per element (Laplace of scale 1)
        return (_valid_weights(batch, i)[:, None] * predicted(i)).sum()

    def at_sampled_chunk(i: int) -> torch.Tensor:
        y = predicted(i)
        a = (y + noise[i]).detach()  # scale 1: a = y + Laplace(0, 1)
        return (_valid_weights(batch, i)[:, None] * (y - a).abs()).sum()

    params = _head_params(policy)
    assert_gram_close(expected, per_sample_gradients(fisher, params, N).numpy())
    assert_gram_close(sampled, per_sample_gradients(at_sampled_chunk, params, N).numpy())


def test_write_fills_a_loan_like_view_row_by_row():
    policy = act_policy(seed=6)
    batch = act_batch(N, seed=7)
    embedder = ACTEmbedder(policy, label="demo", chunk_rows=2)
    out = np.full((N + 2, embedder.dim()), 5.0, np.float32)
    embedder.write(batch, out=out[1 : N + 1])
    whole = ACTEmbedder(policy, label="demo")(batch).numpy()  # one chunk: other GEMM shapes
    np.testing.assert_allclose(out[1 : N + 1], whole, rtol=1e-5, atol=1e-6)
    assert np.all(out[0] == 5.0) and np.all(out[N + 1] == 5.0)


def test_log_prob_is_the_laplace_density_of_the_first_actions():
    policy = act_policy(seed=8)
    batch = act_batch(N, seed=9)
    scale, steps = 0.7, 2
    got = ACTEmbedder(policy, chunk_rows=4).log_prob(batch, scale=scale, steps=steps)
    with torch.no_grad():
        inputs = {k: v for k, v in batch.items() if k.startswith("observation.")}
        y = policy.model(inputs)[0].numpy().astype(np.float64)
    a = batch["action"].numpy().astype(np.float64)
    valid = ~batch["action_is_pad"].numpy()
    ref = np.zeros(N)
    for i in range(N):
        for t in range(steps):
            if valid[i, t]:
                ref[i] += np.sum(-np.abs(a[i, t] - y[i, t]) / scale - np.log(2 * scale))
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-5)


def test_laplace_scale_is_acts_reported_l1_loss():
    policy = act_policy(seed=10)
    batch = act_batch(N, seed=11)
    with torch.no_grad():
        _, info = policy.forward(batch)
    assert laplace_scale(policy, batch) == pytest.approx(info["l1_loss"], rel=1e-5)
    assert laplace_scale(policy, batch, steps=1) > 0


def test_episode_log_likelihoods_sum_frames_per_episode_and_task():
    policy = act_policy(seed=12)
    frames = act_batch(10, seed=13)
    episode = torch.tensor([0, 0, 1, 1, 1, 2, 0, 2, 3, 3])
    n_tasks = 3
    embedder = ACTEmbedder(policy)

    def paired(c: int) -> dict[str, torch.Tensor]:  # the task as a one-hot in the env state
        batch = dict(frames)
        env = batch["observation.environment_state"].clone()
        env[:, :n_tasks] = torch.nn.functional.one_hot(torch.tensor(c), n_tasks).float()
        batch["observation.environment_state"] = env
        return batch

    got = episode_log_likelihoods(
        lambda b: embedder.log_prob(b, scale=0.5), paired, episode, n_episodes=4, n_tasks=n_tasks
    )
    ref = np.zeros((4, n_tasks))
    for c in range(n_tasks):
        per_frame = embedder.log_prob(paired(c), scale=0.5).numpy()
        for f, i in enumerate(episode.tolist()):
            ref[i, c] += per_frame[f]
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-6, atol=1e-6)
    assert got[:, 0].tolist() != got[:, 1].tolist()  # the task changes the likelihood


def test_batches_from_lerobots_pre_processor():
    policy = act_policy(seed=14, images=True)
    stats = {
        "observation.state": _stats(STATE, 1.0, 2.0),
        "observation.environment_state": _stats(ENV, 0.0, 1.0),
        "action": _stats(ACTIONS, -0.5, 0.5),
        CAMERA: {
            "mean": torch.full((3, 1, 1), 0.4),
            "std": torch.full((3, 1, 1), 0.2),
            "min": torch.zeros(3, 1, 1),
            "max": torch.ones(3, 1, 1),
        },
    }
    preprocess, _ = make_pre_post_processors(policy.config, dataset_stats=stats)
    g = torch.Generator().manual_seed(15)
    raw = {
        "observation.state": 1.0 + 2.0 * torch.randn(6, STATE, generator=g),
        "observation.environment_state": torch.randn(6, ENV, generator=g),
        CAMERA: torch.rand(6, 3, 32, 32, generator=g),
        "action": -0.5 + 0.5 * torch.randn(6, CHUNK, ACTIONS, generator=g),
        "action_is_pad": torch.zeros(6, CHUNK, dtype=torch.bool),
        "task": ["reach"] * 6,  # what a LeRobotDataset frame also carries
        "index": torch.arange(6),
        "episode_index": torch.zeros(6, dtype=torch.int64),
    }
    batch = preprocess(raw)
    embedder = ACTEmbedder(policy, label="demo")
    got = embedder(batch)
    # LeRobot's MEAN_STD normalisation written out: (x - mean) / (std + 1e-8); ENV features
    # are not in ACT's normalisation mapping and pass through.
    by_hand = {
        "observation.state": (raw["observation.state"] - 1.0) / (2.0 + 1e-8),
        "observation.environment_state": raw["observation.environment_state"],
        CAMERA: (raw[CAMERA] - 0.4) / (0.2 + 1e-8),
        "action": (raw["action"] + 0.5) / (0.5 + 1e-8),
        "action_is_pad": raw["action_is_pad"],
    }
    np.testing.assert_allclose(got.numpy(), embedder(by_hand).numpy(), rtol=1e-4, atol=1e-6)
    unnormalised = {**by_hand, "action": raw["action"]}
    assert not torch.allclose(got, embedder(unnormalised))  # the statistics were applied


def _stats(dim: int, mean: float, std: float) -> dict[str, torch.Tensor]:
    return {
        "mean": torch.full((dim,), mean),
        "std": torch.full((dim,), std),
        "min": torch.full((dim,), mean - 3 * std),
        "max": torch.full((dim,), mean + 3 * std),
    }
