"""Beyond the exact budget: sampled rankings through the real service and the offline CLI.

A selector started with ``[engine] exact_budget_gflop`` samples the target rows of a per-target
objective whose exact cost B·2·N·R·d exceeds the budget. The sampled scores are checked against
the exact float64 reference (tests/python/reference.py, which never samples): each must lie
within a few of its own reported standard errors, the errors must be calibrated across seeds,
and requests under the budget must stay exact.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import amf_selector
from conftest import Selector, unique_instance
from helpers import assert_agrees, separated_request
from reference import reference_pool, reference_rank

#: 5 MFLOP: the sampled request below costs ~55 MFLOP exactly, so ~270 of its 3,000 rows are drawn.
BUDGET_GFLOP = 0.005
N_TASKS = 6


def large_request(
    seed: int, *, objective: str = "amf", winner: int | None = None
) -> dict[str, Any]:
    """3,000 target rows over 6 tasks, 4 blocks of 8 rows per task, d = 48.

    With ``winner``, the other tasks' candidate rows are shrunk so that it clearly wins.
    """
    rng = np.random.default_rng(seed)
    d, per_task, blocks_per_task, rows_per_block = 48, 500, 4, 8
    centres = rng.normal(size=(N_TASKS, d))
    target_tasks = np.repeat(np.arange(N_TASKS, dtype=np.uint32), per_task)
    targets = centres[target_tasks] + rng.normal(size=(target_tasks.size, d))
    block_task = np.repeat(np.arange(N_TASKS, dtype=np.uint32), blocks_per_task)
    candidate_block = np.repeat(np.arange(block_task.size, dtype=np.uint32), rows_per_block)
    scale = 1.0 + np.arange(N_TASKS) / N_TASKS
    if winner is not None:
        scale = np.where(np.arange(N_TASKS) == winner, 1.0, 0.2)
    candidates = scale[block_task[candidate_block], None] * (
        centres[block_task[candidate_block]] + rng.normal(size=(candidate_block.size, d))
    )
    return {
        "targets": targets.astype(np.float32),
        "target_weights": rng.uniform(0.2, 1.0, size=target_tasks.size).astype(np.float32),
        "target_tasks": target_tasks,
        "candidates": candidates.astype(np.float32),
        "candidate_block": candidate_block,
        "block_task": block_task,
        "conditioning": rng.normal(size=(20, d)).astype(np.float32),
        "objective": objective,
        "seed": seed,
    }


@pytest.fixture(scope="module")
def budget_client(tmp_path_factory: pytest.TempPathFactory):
    log_dir = tmp_path_factory.mktemp("sampled")
    selector = Selector(
        unique_instance("sampled"),
        log_dir,
        config=f"[engine]\nexact_budget_gflop = {BUDGET_GFLOP}\n",
    )
    try:
        with amf_selector.Client(selector.instance, timeout=60.0) as client:
            yield client
    finally:
        selector.stop()


def z_scores(got: amf_selector.Ranking, exact: dict[int, float]) -> np.ndarray:
    assert got.sampling is not None
    stderr = got.sampling.score_stderr
    assert np.all(stderr > 0), f"every stratum is sampled here, yet stderr {stderr}"
    return np.array(
        [(s - exact[int(t)]) / e for t, s, e in zip(got.tasks, got.scores, stderr, strict=True)]
    )


def test_sampled_scores_are_calibrated_against_the_exact_reference(budget_client):
    z_all = []
    for seed in range(12):
        request = large_request(seed)
        got = budget_client.rank(**request)
        assert got.mode == "sampled"
        assert got.sampling is not None
        assert got.sampling.total_targets == 3000
        assert 4 * N_TASKS <= got.sampling.sampled_targets < 600, got.sampling
        assert 0.0 <= got.sampling.top_pick_confidence <= 1.0
        ref = reference_rank(**request)
        exact = dict(zip(ref.tasks.tolist(), ref.scores.tolist(), strict=True))
        assert sorted(got.tasks.tolist()) == sorted(exact)
        z = z_scores(got, exact)
        assert np.all(np.abs(z) < 5.0), f"seed {seed}: z-scores {z}"
        # It really sampled: an exact answer would agree to ~1e-6.
        assert np.max(np.abs(z)) > 1e-3, f"seed {seed}: suspiciously exact {z}"
        z_all.append(z)
    z = np.concatenate(z_all)
    # Calibration: the reported errors are the with-replacement formula, conservative for
    # systematic sampling, so |z| is mostly small; a badly underestimated error fails here.
    assert np.mean(np.abs(z) < 2.0) >= 0.85, f"{np.mean(np.abs(z) < 2.0):.2f} within 2 SE"
    assert np.sqrt(np.mean(z**2)) < 1.5, f"rms z {np.sqrt(np.mean(z**2)):.2f}"


def test_a_clear_winner_is_picked_with_high_confidence(budget_client):
    request = large_request(3, winner=4)
    got = budget_client.rank(**request)
    ref = reference_rank(**request)
    assert got.mode == "sampled" and got.sampling is not None
    assert got.picks.tolist()[0] == int(ref.tasks[0]) == 4
    assert got.sampling.top_pick_confidence > 0.99, got.sampling
    assert "top-pick confidence" in got.summary()


def test_requests_under_the_budget_stay_exact(budget_client):
    for seed in range(4):
        request, ref = separated_request(700 + seed, objective=("amf", "vtl")[seed % 2])
        got = budget_client.rank(**request)
        assert got.mode == "exact" and got.sampling is None
        assert_agrees(got, ref, where=f"seed {seed}")


@pytest.mark.parametrize("objective", ["vtl", "uncertainty"])
def test_objectives_whose_cost_does_not_grow_with_n_stay_exact(budget_client, objective):
    # `uncertainty` reads only the candidates; `vtl` with N > d goes through the targets'
    # second moment (d×d), so neither visits target rows per step and neither is sampled.
    request = large_request(5, objective=objective)
    got = budget_client.rank(**request)
    assert got.mode == "exact" and got.sampling is None
    ref = reference_rank(**request)
    np.testing.assert_allclose(got.scores, ref.scores, rtol=1e-4)


def test_pool_requests_are_sampled_too(budget_client):
    rng = np.random.default_rng(11)
    n_traj, per_traj, d = 12, 10, 40
    pool_traj = np.repeat(np.arange(n_traj, dtype=np.uint32), per_traj)
    request = {
        "pool_embeddings": rng.normal(size=(N_TASKS, n_traj * per_traj, d)).astype(np.float32),
        "pool_traj": pool_traj,
        "traj_task": (np.arange(n_traj) % N_TASKS).astype(np.uint32),
        "traj_loglik": rng.normal(scale=0.3, size=(n_traj, N_TASKS)).astype(np.float32),
        "seed": 4,
    }
    got = budget_client.rank_pool(**request)
    assert got.mode == "sampled" and got.sampling is not None
    assert got.sampling.total_targets == N_TASKS * n_traj * per_traj
    ref = reference_pool(**request)
    exact = dict(zip(ref.tasks.tolist(), ref.scores.tolist(), strict=True))
    z = z_scores(got, exact)
    assert np.all(np.abs(z) < 5.0), z


def test_offline_mode_reports_the_sample(selector_bin: Path, tmp_path: Path):
    request = large_request(1)
    npz, out, config = tmp_path / "r.npz", tmp_path / "r.json", tmp_path / "budget.toml"
    amf_selector.save_request(npz, **request)
    config.write_text(f"[engine]\nexact_budget_gflop = {BUDGET_GFLOP}\n")
    proc = subprocess.run(
        [str(selector_bin), "rank", "--config", str(config), "--input", str(npz)]
        + ["--output", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["mode"] == "sampled"
    assert set(data["sampling"]) == {
        "sampled_targets",
        "total_targets",
        "score_stderr",
        "top_pick_confidence",
    }
    ranking = amf_selector.load_ranking(out)
    assert ranking.sampling is not None
    assert ranking.sampling.score_stderr.shape == ranking.scores.shape
    assert ranking.to_dict()["sampling"] == data["sampling"]
    ref = reference_rank(**request)
    exact = dict(zip(ref.tasks.tolist(), ref.scores.tolist(), strict=True))
    assert np.all(np.abs(z_scores(ranking, exact)) < 5.0)


def test_a_budget_that_is_not_positive_is_refused(selector_bin: Path, tmp_path: Path):
    config = tmp_path / "bad.toml"
    config.write_text("[engine]\nexact_budget_gflop = 0.0\n")
    proc = subprocess.run(
        [str(selector_bin), "serve", "--instance", unique_instance("badbudget")]
        + ["--config", str(config)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode != 0
    assert "engine.exact_budget_gflop" in proc.stderr


def test_session_ranks_are_sampled_against_the_sessions_posterior(budget_client):
    request = large_request(8)
    conditioning = request.pop("conditioning")
    ref = reference_rank(**request, conditioning=conditioning)
    with budget_client.open_session(conditioning[:12], targets=request["targets"]) as session:
        session.append(conditioning[12:])
        got = session.rank(**{k: v for k, v in request.items() if k != "conditioning"})
    assert got.mode == "sampled" and got.sampling is not None
    exact = dict(zip(ref.tasks.tolist(), ref.scores.tolist(), strict=True))
    assert np.all(np.abs(z_scores(got, exact)) < 5.0)
