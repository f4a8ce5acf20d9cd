"""The selector (service and offline CLI) against the independent reference."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

import amf_selector
from helpers import assert_agrees, separated_request
from reference import OBJECTIVES, reference_rank

N_CASES = 30
DIMS = (1, 8, 33, 128)


def case_request(i: int):
    """Case ``i``: every objective, d in {1, 8, 33, 128}, n_D in {0, few, > d}, B in {1, 3}."""
    d = DIMS[i % len(DIMS)]
    n_conditioning = (0, 3 + i % 5, d + 1 + i % 7)[i % 3]
    return separated_request(
        100 + i,
        objective=OBJECTIVES[i % len(OBJECTIVES)],
        d=d,
        n_conditioning=n_conditioning,
        batch_size=(1, 3)[(i // 2) % 2],
        normalize=(i // 5) % 2 == 0,
        n_tasks=1 + i % 6,
    )


@pytest.fixture(scope="module")
def cases():
    return [case_request(i) for i in range(N_CASES)]


def run_offline(selector_bin, tmp_path, request, name="request"):
    npz = tmp_path / f"{name}.npz"
    out = tmp_path / f"{name}.json"
    amf_selector.save_request(npz, **request)
    proc = subprocess.run(
        [str(selector_bin), "rank", "--input", str(npz), "--output", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, f"offline rank failed ({proc.returncode}): {proc.stderr}"
    data = json.loads(out.read_text())
    assert set(data) >= {"ranking", "picks", "diagnostics", "timings"}, sorted(data)
    return amf_selector.Ranking.from_dict(data)


def describe(request) -> str:
    shapes = {k: np.shape(v) for k, v in request.items() if isinstance(v, np.ndarray)}
    scalars = {k: v for k, v in request.items() if not isinstance(v, np.ndarray)}
    return f"{scalars} {shapes}"


def test_cases_cover_the_grid(cases):
    requests = [request for request, _ in cases]
    assert {r["objective"] for r in requests} == set(OBJECTIVES)
    assert {r["targets"].shape[1] for r in requests} == set(DIMS)
    n_d = [r["conditioning"].shape[0] if "conditioning" in r else 0 for r in requests]
    assert 0 in n_d
    assert any(n > r["targets"].shape[1] for n, r in zip(n_d, requests, strict=True))
    assert {r["batch_size"] for r in requests} == {1, 3}
    assert {r["normalize"] for r in requests} == {True, False}


@pytest.mark.parametrize("i", range(N_CASES))
def test_service_agrees_with_reference(client, cases, i):
    request, ref = cases[i]
    got = client.rank(**request)
    assert_agrees(got, ref, where=f"service case {i}: {describe(request)}")
    assert got.mode == "exact"
    assert set(got.timings) == {"decode", "compute", "encode", "round_trip"}


@pytest.mark.parametrize("i", range(N_CASES))
def test_offline_cli_agrees_with_reference(selector_bin, tmp_path, cases, i):
    request, ref = cases[i]
    got = run_offline(selector_bin, tmp_path, request)
    assert_agrees(got, ref, where=f"offline case {i}: {describe(request)}")


def test_service_and_cli_give_identical_answers(client, selector_bin, tmp_path, cases):
    for i in (0, 7, 13):
        request, _ = cases[i]
        online = client.rank(**request)
        offline = run_offline(selector_bin, tmp_path, request, name=f"same{i}")
        assert online.ranking == offline.ranking
        assert online.picks.tolist() == offline.picks.tolist()


# ---------------------------------------------------------------------------------------------
# Adversarial requests


def disjoint_tasks(n_tasks: int, per_task_dim: int, *, n_targets=6, block_rows=3, seed=0):
    """Tasks on disjoint coordinates with identical patterns: task c uses its own block of dims."""
    rng = np.random.default_rng(seed)
    pattern_t = rng.normal(size=(n_targets, per_task_dim))
    pattern_c = pattern_t[:block_rows] + 0.3 * rng.normal(size=(block_rows, per_task_dim))
    d = n_tasks * per_task_dim
    targets = np.zeros((n_tasks * n_targets, d), np.float32)
    candidates = np.zeros((n_tasks * block_rows, d), np.float32)
    for c in range(n_tasks):
        cols = slice(c * per_task_dim, (c + 1) * per_task_dim)
        targets[c * n_targets : (c + 1) * n_targets, cols] = pattern_t
        candidates[c * block_rows : (c + 1) * block_rows, cols] = pattern_c
    return {
        "targets": targets,
        "target_tasks": np.repeat(np.arange(n_tasks), n_targets).astype(np.uint32),
        "candidates": candidates,
        "candidate_block": np.repeat(np.arange(n_tasks), block_rows).astype(np.uint32),
        "block_task": np.arange(n_tasks, dtype=np.uint32),
    }


@pytest.mark.parametrize("objective", ["amf", "vtl", "uncertainty"])
def test_batch_over_identical_disjoint_tasks_picks_each_once_before_repeats(
    client, selector_bin, tmp_path, objective
):
    n_tasks = 4
    request = dict(disjoint_tasks(n_tasks, 2), objective=objective, batch_size=2 * n_tasks)
    for got in (client.rank(**request), run_offline(selector_bin, tmp_path, request)):
        picks = got.picks.tolist()
        assert sorted(picks[:n_tasks]) == list(range(n_tasks)), picks
        assert sorted(picks[n_tasks:]) == list(range(n_tasks)), picks
    ref = reference_rank(**request)
    assert sorted(ref.picks[:n_tasks]) == list(range(n_tasks))


@pytest.mark.parametrize("covered", [0, 1])
@pytest.mark.parametrize("objective", ["amf", "vtl", "uncertainty"])
def test_heavily_covered_task_ranks_below_uncovered_one(client, covered, objective):
    request = disjoint_tasks(2, 4, seed=3)
    rows = request["targets"][request["target_tasks"] == covered]
    request["conditioning"] = np.repeat(rows, 10, axis=0)
    request["objective"] = objective
    got = client.rank(**request)
    assert got.tasks.tolist() == [1 - covered, covered], got.ranking
    assert got.best == 1 - covered
    diag = got.diagnostics.mean_posterior_variance
    assert diag[covered] < diag[1 - covered]
    assert_agrees(got, reference_rank(**request), where=f"coverage {objective}")


def test_duplicated_rows(client, selector_bin, tmp_path):
    request, _ = separated_request(7, objective="amf", d=8, n_conditioning=4, batch_size=3)
    dup = dict(request)
    dup["targets"] = np.repeat(request["targets"], 3, axis=0)
    for key in ("target_weights", "target_tasks"):
        if key in request:
            dup[key] = np.repeat(request[key], 3)
    dup["conditioning"] = np.repeat(request["conditioning"], 4, axis=0)
    # Every candidate row twice (blocks stay contiguous).
    dup["candidates"] = np.repeat(request["candidates"], 2, axis=0)
    dup["candidate_block"] = np.repeat(request["candidate_block"], 2)
    ref = reference_rank(**dup)
    assert_agrees(client.rank(**dup), ref, where="duplicated rows, service")
    assert_agrees(run_offline(selector_bin, tmp_path, dup), ref, where="duplicated rows, cli")


def test_task_whose_block_weights_are_all_zero_averages_its_blocks(client):
    request, _ = separated_request(9, objective="vtl", d=8, n_tasks=3, batch_size=3)
    weights = np.ones(request["block_task"].shape[0], np.float32)
    task = int(request["block_task"][0])
    weights[request["block_task"] == task] = 0.0
    got = client.rank(**dict(request, block_weight=weights))
    assert_agrees(got, reference_rank(**dict(request, block_weight=weights)), where="zero weights")


def test_all_zero_candidate_block_and_identical_candidates(client):
    request = disjoint_tasks(3, 2, seed=5)
    request["candidates"][:3] = 0.0  # task 0's only block holds zero rows: no information
    got = client.rank(**request)
    ref = reference_rank(**request)
    assert got.tasks[-1] == 0 and ref.tasks[-1] == 0
    np.testing.assert_allclose(got.scores[-1], 0.0, atol=1e-9)
