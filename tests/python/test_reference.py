"""The reference on its own: closed forms and invariants of docs/design.md#semantics-of-rank.

These run without a selector, so the reference is trusted before it judges the selector.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import random_request
from reference import SplitMix64, reference_rank


def test_splitmix64_known_outputs():
    rng = SplitMix64(0)
    assert [rng.next() for _ in range(3)] == [
        0xE220A8397B1DCDAF,
        0x6E789E6AA1B965F4,
        0x06C45D188009454F,
    ]


def test_vtl_one_row_blocks_equal_closed_form():
    rng = np.random.default_rng(1)
    d, n, k = 6, 40, 5
    targets = rng.normal(size=(n, d)).astype(np.float32)
    candidates = rng.normal(size=(k, d)).astype(np.float32)
    rho2, sigma2 = 0.3, 2.0
    ref = reference_rank(
        targets=targets,
        candidates=candidates,
        candidate_block=np.arange(k),
        block_task=np.arange(k),
        objective="vtl",
        noise_var=rho2,
        prior_var=sigma2,
        normalize=False,
    )
    x, c = targets.astype(np.float64), candidates.astype(np.float64)
    # v_a - v_a|b = (s x_a.x_b)^2 / (s |x_b|^2 + rho2), weights 1/n.
    expected = ((sigma2 * x @ c.T) ** 2 / (sigma2 * (c * c).sum(1) + rho2)).mean(0)
    got = dict(ref.ranking)
    np.testing.assert_allclose([got[b] for b in range(k)], expected, rtol=1e-12)


def test_block_equal_to_target_row_follows_1d_formula():
    # d = 1, one target row x and a block holding exactly x:
    # v = s x^2 and v|b = s x^2 rho2 / (s x^2 + rho2).
    x, rho2, sigma2 = 1.7, 0.1, 1.0
    for objective in ("amf", "vtl"):
        ref = reference_rank(
            targets=[[x]],
            candidates=[[x]],
            candidate_block=[0],
            block_task=[0],
            objective=objective,
            normalize=False,
        )
        v = sigma2 * np.float32(x) ** 2
        v_b = v * rho2 / (v + rho2)
        want = 0.5 * np.log((v + rho2) / (v_b + rho2)) if objective == "amf" else v - v_b
        np.testing.assert_allclose(ref.scores, [want], rtol=1e-6)


def test_normalize_makes_scores_scale_free():
    request = random_request(3, objective="amf", d=8, n_conditioning=4)
    base = reference_rank(**{**request, "normalize": True})
    scaled = dict(request, normalize=True)
    for key in ("targets", "candidates", "conditioning"):
        scaled[key] = request[key] * np.float32(4.0)
    other = reference_rank(**scaled)
    assert other.tasks.tolist() == base.tasks.tolist()
    np.testing.assert_allclose(other.scores, base.scores, rtol=1e-5)


@pytest.mark.parametrize("objective", ["amf", "vtl", "uncertainty"])
def test_gains_are_non_negative_and_conditioning_reduces_them(objective):
    for seed in range(5):
        request = random_request(seed, objective=objective, n_conditioning=0, batch_size=1)
        request.pop("conditioning", None)
        free = reference_rank(**request)
        assert np.all(free.scores >= -1e-12)
        covered = dict(request, conditioning=request["candidates"])
        conditioned = reference_rank(**covered)
        by_task = dict(conditioned.ranking)
        for task, score in free.ranking:
            assert by_task[task] <= score + 1e-9


def test_uncertainty_is_mean_block_variance_without_conditioning():
    rng = np.random.default_rng(4)
    cands = rng.normal(size=(5, 3)).astype(np.float32)
    ref = reference_rank(
        targets=np.ones((2, 3), np.float32),
        candidates=cands,
        candidate_block=[0, 0, 1, 1, 1],
        block_task=[0, 1],
        objective="uncertainty",
        normalize=False,
    )
    c = cands.astype(np.float64)
    norms = (c * c).sum(1)
    assert dict(ref.ranking) == pytest.approx({0: norms[:2].mean(), 1: norms[2:].mean()})


def test_block_weights_average_gains_within_a_task():
    rng = np.random.default_rng(5)
    targets = rng.normal(size=(10, 4)).astype(np.float32)
    cands = rng.normal(size=(3, 4)).astype(np.float32)
    common = {"targets": targets, "candidates": cands, "candidate_block": [0, 1, 2]}
    single = reference_rank(**common, block_task=[0, 1, 2], objective="vtl")
    gains = dict(single.ranking)
    mixed = reference_rank(**common, block_task=[0, 0, 1], block_weight=[1.0, 3.0, 1.0])
    assert mixed.tasks.size == 2
    mixed_vtl = reference_rank(
        **common, block_task=[0, 0, 1], block_weight=[1.0, 3.0, 1.0], objective="vtl"
    )
    assert dict(mixed_vtl.ranking)[0] == pytest.approx((gains[0] + 3 * gains[1]) / 4)


def test_greedy_pick_conditions_on_highest_weight_block():
    # Two identical tasks: after picking task 0 its best block joins D, so task 1 comes next.
    e = np.eye(2, dtype=np.float32)
    ref = reference_rank(
        targets=e,
        candidates=e,
        candidate_block=[0, 1],
        block_task=[0, 1],
        batch_size=4,
    )
    assert ref.picks[:2] == [0, 1]
    assert ref.tasks.tolist() == [0, 1]


def test_uniform_and_rebalance():
    common = {
        "targets": np.ones((2, 1), np.float32),
        "candidates": np.ones((3, 1), np.float32),
        "candidate_block": [0, 1, 2],
        "block_task": [4, 1, 2],
    }
    uni = reference_rank(**common, objective="uniform", batch_size=8, seed=7)
    rng = SplitMix64(7)
    assert uni.picks == [[1, 2, 4][(rng.next() * 3) >> 64] for _ in range(8)]
    assert uni.tasks.tolist() == [1, 2, 4] and uni.scores.tolist() == [0, 0, 0]
    reb = reference_rank(**common, objective="rebalance", task_counts=[0, 3, 1, 0, 1], batch_size=4)
    assert reb.ranking == [(2, -1.0), (4, -1.0), (1, -3.0)]
    assert reb.picks == [2, 4, 2, 4]


def test_unranked_tasks_and_diagnostics():
    request = random_request(11, objective="amf", n_tasks=4)
    ref = reference_rank(**request)
    assert set(ref.tasks.tolist()) == set(np.unique(request["block_task"]).tolist())
    if "target_tasks" in request:
        assert ref.n_targets.sum() == request["targets"].shape[0]
