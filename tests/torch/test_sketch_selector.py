"""Sketched all-parameter embeddings through real shared memory and the real selector.

The selector sees ordinary rows of width k: the answer to a loan filled by
``Embedder(params="all", sketch=k).write`` equals the independent float64 reference on the
same rows, and the space (parameters, k, seed) passed with the request is echoed in the
:class:`~amf_selector.Ranking` and its JSON; a space of the wrong width is refused before
anything is sent, and the selector keeps serving.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import assert_agrees
from reference import reference_rank

from amf_selector import Ranking, common_space
from amf_selector.torch import Embedder
from policies import A, gaussian_mlp

S, T, K = 3, 3, 48
N_TARGETS, ROWS_PER_BLOCK, N_DEMO = 30, 3, 4


def _observe(states: torch.Tensor, tasks: torch.Tensor) -> torch.Tensor:
    return torch.cat([states, torch.nn.functional.one_hot(tasks, T).float()], dim=-1)


def test_sketched_rows_rank_like_the_reference_and_carry_their_space(client):
    g = torch.Generator().manual_seed(4)
    policy = gaussian_mlp(seed=2, obs=S + T)
    target_tasks = torch.arange(T).repeat_interleave(N_TARGETS // T)
    targets = _observe(torch.randn(N_TARGETS, S, generator=g), target_tasks)
    block_task = torch.arange(T).repeat_interleave(2)
    row_task = block_task.repeat_interleave(ROWS_PER_BLOCK)
    candidates = _observe(torch.randn(row_task.numel(), S, generator=g), row_task)
    demos = _observe(torch.randn(N_DEMO, S, generator=g), torch.tensor([0, 0, 1, 2]))
    demo_actions = torch.randn(N_DEMO, A, generator=g)
    embedder = Embedder(policy, params="all", sketch=K, sketch_seed=11, chunk_rows=8)
    demo = Embedder(policy, params="all", sketch=K, sketch_seed=11, label="demo")
    space = common_space(embedder.space, demo.space)
    candidate_block = np.repeat(np.arange(block_task.numel()), ROWS_PER_BLOCK).astype(np.uint32)
    with client.loan(
        n_targets=N_TARGETS,
        n_candidates=row_task.numel(),
        dim=embedder.dim(),
        n_blocks=block_task.numel(),
        n_tasks=T,
        n_conditioning=N_DEMO,
    ) as req:
        embedder.write(targets, out=req.targets)
        embedder.write(candidates, out=req.candidates)
        demo.write(demos, actions=demo_actions, out=req.conditioning)
        req.candidate_block[:] = candidate_block
        req.block_task[:] = block_task.numpy().astype(np.uint32)
        with pytest.raises(ValueError, match=f"embedding_space has width 7 .* rows have width {K}"):
            req.send(embedding_space=type(space)(**{**space.to_dict(), "dim": 7}))
        ranking = req.send(objective="amf", batch_size=2, embedding_space=space)
    ref = reference_rank(
        targets=embedder(targets).numpy(),
        candidates=embedder(candidates).numpy(),
        conditioning=demo(demos, actions=demo_actions).numpy(),
        candidate_block=candidate_block,
        block_task=block_task.numpy().astype(np.uint32),
        objective="amf",
        batch_size=2,
        n_tasks=T,
    )
    assert_agrees(ranking, ref, where="sketched loan")
    assert ranking.embedding_space == space
    assert ranking.embedding_space.k == K and ranking.embedding_space.seed == 11
    assert "countsketch k=48 seed=11" in ranking.summary()
    echoed = Ranking.from_dict(ranking.to_dict())
    assert echoed.embedding_space == space
    # The selector still serves after the refused send.
    assert client.rank(
        targets=ref_rows(K), candidates=ref_rows(K), candidate_block=[0, 0], block_task=[0]
    ).tasks.tolist() == [0]


def ref_rows(k: int) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(2, k)).astype(np.float32)
