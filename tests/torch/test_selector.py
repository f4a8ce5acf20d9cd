"""End to end: torch embeddings written into real shared memory and ranked by the real selector.

A Gaussian MLP policy on (state, one-hot task); targets, candidate blocks and demonstrated
conditioning rows are embedded by :class:`Embedder.write` straight into a ``client.loan(...)``;
the answer must equal ``client.rank(...)`` of the same arrays sent by copy and the independent
float64 numpy reference (``tests/python/reference.py``). The same for a pool request whose
``traj_loglik`` comes from :func:`trajectory_log_likelihoods`. And bad input raised by the
embedder leaves a loan untouched and the selector serving.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import assert_agrees, well_separated
from reference import reference_pool, reference_rank

from amf_selector.torch import Embedder, GaussianNLL, trajectory_log_likelihoods
from policies import A, gaussian_mlp

S, T = 3, 4  # state size, tasks
N_TARGETS, ROWS_PER_BLOCK, BLOCKS_PER_TASK, N_DEMO = 48, 4, 2, 6


def _observe(states: torch.Tensor, tasks: torch.Tensor) -> torch.Tensor:
    return torch.cat([states, torch.nn.functional.one_hot(tasks, T).float()], dim=-1)


@pytest.fixture(scope="module")
def problem():
    g = torch.Generator().manual_seed(21)
    policy = gaussian_mlp(seed=3, obs=S + T)
    target_tasks = torch.arange(T).repeat_interleave(N_TARGETS // T)
    targets = _observe(torch.randn(N_TARGETS, S, generator=g), target_tasks)
    block_task = torch.arange(T).repeat_interleave(BLOCKS_PER_TASK)
    row_task = block_task.repeat_interleave(ROWS_PER_BLOCK)
    candidates = _observe(torch.randn(row_task.numel(), S, generator=g), row_task)
    demo_tasks = torch.tensor([0, 0, 1, 1, 1, 2])
    demos = _observe(torch.randn(N_DEMO, S, generator=g), demo_tasks)
    demo_actions = torch.randn(N_DEMO, A, generator=g)
    return {
        "policy": policy,
        "targets": targets,
        "target_tasks": target_tasks.numpy().astype(np.uint32),
        "candidates": candidates,
        "candidate_block": np.repeat(np.arange(T * BLOCKS_PER_TASK), ROWS_PER_BLOCK).astype(
            np.uint32
        ),
        "block_task": block_task.numpy().astype(np.uint32),
        "demos": demos,
        "demo_actions": demo_actions,
    }


@pytest.mark.parametrize("objective", ["amf", "vtl"])
def test_loaned_embeddings_rank_like_copies_and_the_reference(client, problem, objective):
    embedder = Embedder(problem["policy"], "4", chunk_rows=16)  # several chunks per section
    demo = Embedder(problem["policy"], "4", label="demo", chunk_rows=4)
    d = embedder.dim()
    n_cand = problem["candidates"].shape[0]
    with client.loan(
        n_targets=N_TARGETS,
        n_candidates=n_cand,
        dim=d,
        n_blocks=problem["block_task"].size,
        n_tasks=T,
        n_conditioning=N_DEMO,
        target_tasks=True,
    ) as req:
        embedder.write(problem["targets"], out=req.targets)
        embedder.write(problem["candidates"][:10], out=req.candidates[:10])  # two calls, one view
        embedder.write(problem["candidates"][10:], out=req.candidates[10:])
        demo.write(problem["demos"], actions=problem["demo_actions"], out=req.conditioning)
        req.target_tasks[:] = problem["target_tasks"]
        req.candidate_block[:] = problem["candidate_block"]
        req.block_task[:] = problem["block_task"]
        loaned = req.send(objective=objective, batch_size=3)

    arrays = {
        "targets": embedder(problem["targets"]).numpy(),
        "candidates": embedder(problem["candidates"]).numpy(),
        "conditioning": demo(problem["demos"], actions=problem["demo_actions"]).numpy(),
        "target_tasks": problem["target_tasks"],
        "candidate_block": problem["candidate_block"],
        "block_task": problem["block_task"],
    }
    copied = client.rank(**arrays, objective=objective, batch_size=3, n_tasks=T)
    ref = reference_rank(**arrays, objective=objective, batch_size=3, n_tasks=T)
    assert well_separated(ref, objective), "the test problem has near-ties: pick another seed"
    assert_agrees(loaned, ref, where=f"loan {objective}")
    assert_agrees(copied, ref, where=f"copy {objective}")
    assert loaned.tasks.tolist() == copied.tasks.tolist()
    np.testing.assert_allclose(loaned.scores, copied.scores, rtol=1e-6)


def test_pool_request_with_torch_log_likelihoods(client, problem):
    policy = problem["policy"]
    g = torch.Generator().manual_seed(5)
    m, steps = 6, 5
    traj_task = torch.tensor([0, 1, 2, 3, 0, 2])
    states = torch.randn(m, steps, S, generator=g)
    with torch.no_grad():  # actions of a noisy expert close to the policy on its own task
        own = policy(_observe(states.flatten(0, 1), traj_task.repeat_interleave(steps)))
        actions = own[:, :A] + 0.3 * torch.randn(m * steps, A, generator=g)
    actions = actions.reshape(m, steps, A)
    nll = GaussianNLL()
    loglik = trajectory_log_likelihoods(
        lambda s, c, a: nll.log_prob(policy(_observe(s, c)), a), states, actions, n_tasks=T
    ).numpy()
    embedder = Embedder(policy, "4", chunk_rows=7)
    pool = np.empty((T, m * steps, embedder.dim()), np.float32)
    flat = states.flatten(0, 1)
    for c in range(T):
        embedder.write(_observe(flat, torch.full((m * steps,), c)), out=pool[c])
    request = {
        "pool_embeddings": pool,
        "pool_traj": np.repeat(np.arange(m), steps).astype(np.uint32),
        "traj_task": traj_task.numpy().astype(np.uint32),
        "traj_loglik": loglik,
        "batch_size": 2,
        "temperature": 0.5,
    }
    got = client.rank_pool(**request)
    ref = reference_pool(**request)
    assert got.tasks.tolist() == ref.tasks.tolist()
    assert got.picks.tolist() == ref.picks
    np.testing.assert_allclose(got.scores, ref.scores, rtol=1e-4)
    np.testing.assert_allclose(
        got.diagnostics.effective_sample_size, ref.effective_sample_size, rtol=1e-5
    )


def test_bad_input_leaves_the_loan_untouched_and_the_selector_serving(client, problem):
    embedder = Embedder(problem["policy"], "4", label="demo")
    d = embedder.dim()
    with client.loan(n_targets=N_DEMO, n_candidates=1, dim=d, n_blocks=1, n_tasks=1) as req:
        req.targets[:] = 7.0
        with pytest.raises(ValueError, match="actions must have the prediction's shape"):
            embedder.write(problem["demos"], actions=torch.zeros(N_DEMO, A + 1), out=req.targets)
        with pytest.raises(ValueError, match=r"out must have shape \(48, "):
            embedder.write(problem["targets"], actions=torch.zeros(48, A), out=req.targets)
        assert np.all(req.targets == 7.0)
    ranking = client.rank(
        targets=np.eye(2, d, dtype=np.float32),
        candidates=np.eye(2, d, dtype=np.float32),
        candidate_block=np.array([0, 1], np.uint32),
        block_task=np.array([0, 1], np.uint32),
    )
    assert sorted(ranking.tasks.tolist()) == [0, 1]
