"""Bad input to the LeRobot adapters: a clear error naming what is wrong, before any write.

Each case checks the message (the key, the expected and the given shape, the fix) and that a
destination array standing in for a loan is left untouched.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from amf_selector.lerobot import (
    ACTEmbedder,
    DiffusionEmbedder,
    episode_log_likelihoods,
    laplace_scale,
)
from amf_selector.torch import NonFiniteEmbeddingError
from lerobot_policies import (
    ACTIONS,
    CHUNK,
    ENV,
    HORIZON,
    OBS_STEPS,
    act_batch,
    act_policy,
    diffusion_batch,
    diffusion_policy,
)

N = 5


@pytest.fixture(scope="module")
def act():
    return act_policy(seed=1)


@pytest.fixture(scope="module")
def diffusion():
    return diffusion_policy(seed=1)


def _untouched(write, dim: int, match: str, error: type[Exception] = ValueError) -> None:
    out = np.full((N, dim), 3.0, np.float32)
    with pytest.raises(error, match=match):
        write(out)
    assert np.all(out == 3.0), "the destination was written before the error"


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (
            lambda b: b.pop("observation.environment_state"),
            ValueError,
            r"batch is missing \['observation.environment_state'\]; ACT needs the "
            r"demonstrated actions and its input features",
        ),
        (lambda b: b.pop("action"), ValueError, r"batch is missing \['action'\]"),
        (
            lambda b: b.update({"observation.environment_state": torch.zeros(N, ENV + 1)}),
            ValueError,
            rf"batch\['observation.environment_state'\] has shape \({N}, {ENV + 1}\); ACT "
            rf"expects \(n, {ENV}\)",
        ),
        (
            lambda b: b.update({"action": torch.zeros(N, CHUNK + 1, ACTIONS)}),
            ValueError,
            rf"batch\['action'\] has shape \({N}, {CHUNK + 1}, {ACTIONS}\); ACT expects "
            rf"\(n, {CHUNK}, {ACTIONS}\)",
        ),
        (
            lambda b: b.update({"observation.state": b["observation.state"][:3]}),
            ValueError,
            r"batch\['observation.environment_state'\] has 5 rows but batch\['observation.state'\] "
            r"has 3: every key holds one row per state",
        ),
        (
            lambda b: b.update({"observation.state": b["observation.state"].numpy()}),
            TypeError,
            r"batch\['observation.state'\] must be a torch.Tensor; got ndarray \(run the "
            r"policy's pre-processor",
        ),
        (
            lambda b: b.update({"observation.state": b["observation.state"].long()}),
            ValueError,
            r"batch\['observation.state'\] has dtype torch.int64; ACT needs floating point",
        ),
        (
            lambda b: b.update({"action_is_pad": torch.zeros(N, CHUNK - 1, dtype=torch.bool)}),
            ValueError,
            rf"batch\['action_is_pad'\] has shape \({N}, {CHUNK - 1}\); ACT expects \({N}, "
            rf"{CHUNK}\)",
        ),
        (
            lambda b: b.update({"action_is_pad": torch.zeros(N, CHUNK)}),
            TypeError,
            r"batch\['action_is_pad'\] must be a bool tensor",
        ),
        (
            lambda b: b.update({"observation.state": b["observation.state"].to("meta")}),
            ValueError,
            r"observation.state'\] is on meta but the embedder's head is on cpu",
        ),
    ],
    ids=[
        "missing-input",
        "missing-action",
        "input-shape",
        "action-shape",
        "row-count",
        "numpy",
        "integer",
        "pad-shape",
        "pad-dtype",
        "device",
    ],
)
def test_act_bad_batches(act, change, error, match):
    embedder = ACTEmbedder(act, label="demo")
    batch = act_batch(N)
    change(batch)
    _untouched(lambda out: embedder.write(batch, out=out), embedder.dim(), match, error)


def test_act_rejects_a_non_mapping_a_training_policy_and_a_wrong_class(act, diffusion):
    embedder = ACTEmbedder(act)
    with pytest.raises(TypeError, match="batch must be a dict of LeRobot features"):
        embedder(torch.zeros(N, 3))
    with pytest.raises(TypeError, match="policy must be a lerobot ACTPolicy; got Diffusion"):
        ACTEmbedder(diffusion)
    with pytest.raises(ValueError, match=r"label='sampled' needs seed="):
        ACTEmbedder(act, label="sampled")(act_batch(N))
    act.train()
    try:
        with pytest.raises(ValueError, match=r"in training mode.*call policy.eval\(\)"):
            embedder(act_batch(N))
    finally:
        act.eval()
    with pytest.raises(ValueError, match=r"steps must be in \[1, 5\]"):
        embedder.log_prob(act_batch(N), scale=1.0, steps=0)
    padded = act_batch(N)
    padded["action_is_pad"][:] = True
    with pytest.raises(ValueError, match="every step of the batch is padding"):
        laplace_scale(act, padded)


def test_act_bad_out_is_refused_before_anything_runs(act):
    embedder = ACTEmbedder(act)
    batch = act_batch(N)
    _untouched(
        lambda out: embedder.write(batch, out=out[:, :-1]),
        embedder.dim(),
        rf"out must have shape \({N}, {embedder.dim()}\)",
    )
    with pytest.raises(TypeError, match="out must be float32"):
        embedder.write(batch, out=np.zeros((N, embedder.dim())))


def test_act_non_finite_rows_are_named(act):
    batch = act_batch(N)
    batch["observation.state"][3, 0] = float("nan")
    with pytest.raises(NonFiniteEmbeddingError, match=r"rows 3"):
        ACTEmbedder(act, chunk_rows=2)(batch)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (
            lambda b: b.pop("action"),
            ValueError,
            r"batch is missing \['action'\]; Diffusion Policy needs the demonstrated actions",
        ),
        (
            lambda b: b.update({"observation.state": b["observation.state"][:, 0]}),
            ValueError,
            rf"batch\['observation.state'\] has shape \({N}, 3\); Diffusion Policy expects "
            rf"\(n, {OBS_STEPS}, 3\)",
        ),
        (
            lambda b: b.update({"action": torch.zeros(N, HORIZON - 1, ACTIONS)}),
            ValueError,
            rf"expects \(n, {HORIZON}, {ACTIONS}\)",
        ),
        (
            lambda b: b.update({"action": b["action"].to("meta")}),
            ValueError,
            r"batch\['action'\] is on meta but the policy is on cpu",
        ),
    ],
    ids=["missing-action", "no-obs-steps", "horizon", "device"],
)
def test_diffusion_bad_batches(diffusion, change, error, match):
    embedder = DiffusionEmbedder(diffusion, timesteps_per_row=2)
    batch = diffusion_batch(N)
    change(batch)
    _untouched(lambda out: embedder.write(batch, out=out), embedder.dim(), match, error)


def test_diffusion_options_and_non_finite_rows(diffusion, act):
    with pytest.raises(ValueError, match=r"timesteps_per_row must be in \[1, 100\]"):
        DiffusionEmbedder(diffusion, timesteps_per_row=101)
    with pytest.raises(TypeError, match="policy must be a lerobot DiffusionPolicy; got ACT"):
        DiffusionEmbedder(act)
    embedder = DiffusionEmbedder(diffusion, timesteps_per_row=3, chunk_rows=2)
    with pytest.raises(TypeError, match="seed must be an int"):
        embedder(diffusion_batch(N), seed=1.5)  # type: ignore[arg-type]
    batch = diffusion_batch(N)
    batch["action"][3, 2, 1] = float("inf")
    # Rows of the batch, not of the (row, timestep) pairs the U-Net ran on.
    with pytest.raises(
        NonFiniteEmbeddingError, match=r"1 embedding row\(s\) of rows \[2, 4\).*rows 3"
    ):
        embedder(batch)


def test_episode_log_likelihoods_bad_input():
    def per_frame(batch):
        return torch.zeros(4)

    episode = torch.tensor([0, 0, 1, 1])
    with pytest.raises(ValueError, match=r"episode ids must be in \[0, 1\)"):
        episode_log_likelihoods(per_frame, lambda c: {}, episode, n_episodes=1, n_tasks=2)
    with pytest.raises(ValueError, match=r"episodes \[2\] have no frame"):
        episode_log_likelihoods(per_frame, lambda c: {}, episode, n_episodes=3, n_tasks=2)
    with pytest.raises(ValueError, match=r"log_prob must return shape \(4,\)"):
        episode_log_likelihoods(
            lambda b: torch.zeros(3), lambda c: {}, episode, n_episodes=2, n_tasks=2
        )
    with pytest.raises(ValueError, match="not finite.*first: episode 1, task 0"):
        episode_log_likelihoods(
            lambda b: torch.tensor([0.0, 0.0, -float("inf"), 0.0]),
            lambda c: {},
            episode,
            n_episodes=2,
            n_tasks=2,
        )
