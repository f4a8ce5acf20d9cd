"""Pool and GP requests (service and offline CLI) against the independent brute-force reference.

The reference (``reference.reference_pool`` / ``reference.reference_gp``) computes the
importance weights in log space and ranks with dense float64 GPs: explicit embeddings for pool
requests, the explicit product kernel over (state, task) pairs for GP requests (never features).
"""

from __future__ import annotations

import json
import math
import subprocess
from typing import Any

import numpy as np
import pytest

import amf_selector
from helpers import SCORE_RTOL, well_separated
from reference import (
    OBJECTIVES,
    ReferenceResult,
    reference_gp,
    reference_importance_weights,
    reference_pool,
)

N_CASES = 24
TASKS = (1, 2, 3, 5)
TEMPERATURES = (0.5, 1.0, 2.0)
MAX_PROXIES = (0, 1, 2)
CONDITIONING = ("absent", "explicit", "empty")
KERNELS = ("rbf", "matern52")
STATE_DIMS = (1, 2, 4)

#: Worst relative score error seen against the reference, by request kind (for the report).
WORST: dict[str, float] = {"pool": 0.0, "gp": 0.0}


# ---------------------------------------------------------------------------------------------
# Random requests


def _trajectories(rng: np.random.Generator, n_tasks: int, gap: float) -> dict[str, np.ndarray]:
    n_traj = int(rng.integers(2, 7))
    lengths = rng.integers(1, 5, size=n_traj)
    traj_task = rng.integers(0, n_tasks, size=n_traj)
    # Log-likelihoods: a trajectory is most likely under its own task, by a gap of ~`gap` nats.
    loglik = -np.abs(rng.normal(scale=gap, size=(n_traj, n_tasks))) - lengths[:, None]
    loglik[np.arange(n_traj), traj_task] = -lengths + rng.normal(scale=0.1, size=n_traj)
    return {
        "pool_traj": np.repeat(np.arange(n_traj), lengths).astype(np.uint32),
        "traj_task": traj_task.astype(np.uint32),
        "traj_loglik": loglik.astype(np.float32),
    }


def _common(rng: np.random.Generator, i: int, n_tasks: int, request: dict[str, Any]) -> None:
    request["objective"] = OBJECTIVES[i % len(OBJECTIVES)]
    request["temperature"] = TEMPERATURES[i % len(TEMPERATURES)]
    request["max_proxies"] = MAX_PROXIES[(i // 3) % len(MAX_PROXIES)]
    request["batch_size"] = (1, 3)[(i // 2) % 2]
    request["seed"] = int(rng.integers(0, 2**63))
    if rng.random() < 0.6:
        mu = rng.uniform(0.2, 2.0, size=n_tasks)
        if n_tasks > 1 and rng.random() < 0.3:
            mu[0] = 0.0
        request["task_weights"] = mu.astype(np.float32)
    if request["objective"] == "rebalance" or rng.random() < 0.3:
        request["task_counts"] = rng.integers(0, 4, size=n_tasks).astype(np.uint32)
    if rng.random() < 0.3:
        request["noise_var"] = float(rng.choice([0.02, 0.5]))


def random_pool_request(seed: int, i: int) -> dict[str, Any]:
    """Case ``i`` of the pool grid: T, objective, tau, max_proxies, conditioning mode, d."""
    rng = np.random.default_rng(seed)
    n_tasks = TASKS[i % len(TASKS)]
    d = (3, 8, 17)[i % 3]
    request: dict[str, Any] = _trajectories(rng, n_tasks, gap=float(rng.choice([0.5, 2.0, 6.0])))
    n_states = request["pool_traj"].shape[0]
    state_part = rng.normal(size=(1, n_states, d))
    task_part = rng.normal(size=(n_tasks, 1, d))
    emb = state_part + 0.8 * task_part + 0.3 * rng.normal(size=(n_tasks, n_states, d))
    request["pool_embeddings"] = (emb / math.sqrt(d)).astype(np.float32)
    mode = CONDITIONING[(i // 4) % len(CONDITIONING)]
    if mode == "explicit":
        request["conditioning"] = (rng.normal(size=(int(rng.integers(1, 7)), d)) / d).astype(
            np.float32
        )
    elif mode == "empty":
        request["conditioning"] = np.empty((0, d), np.float32)
    request["normalize"] = bool(i % 2)
    _common(rng, i, n_tasks, request)
    if rng.random() < 0.3:
        request["prior_var"] = float(rng.choice([0.5, 2.0]))
    return request


def random_gp_request(seed: int, i: int) -> dict[str, Any]:
    """Case ``i`` of the GP grid: T, d_s, kernel, objective, tau, max_proxies, conditioning."""
    rng = np.random.default_rng(seed)
    n_tasks = TASKS[i % len(TASKS)]
    d_s = STATE_DIMS[i % len(STATE_DIMS)]
    request: dict[str, Any] = _trajectories(rng, n_tasks, gap=float(rng.choice([0.5, 2.0, 6.0])))
    n_states = request["pool_traj"].shape[0]
    angles = 2 * math.pi * np.arange(n_tasks) / max(n_tasks, 1) + rng.normal(scale=0.1)
    request["task_features"] = np.stack([np.cos(angles), np.sin(angles)], 1).astype(np.float32)
    request["pool_states"] = rng.normal(scale=0.8, size=(n_states, d_s)).astype(np.float32)
    mode = CONDITIONING[(i // 4) % len(CONDITIONING)]
    if mode == "empty" and OBJECTIVES[i % len(OBJECTIVES)] == "uncertainty":
        # Every pair has prior variance prior_var: an exact tie the reference breaks by id and
        # the selector's f32 features by rounding noise. Not a meaningful comparison.
        mode = "explicit"
    if mode == "explicit":
        n_d = int(rng.integers(1, 7))
        request["conditioning_states"] = rng.normal(size=(n_d, d_s)).astype(np.float32)
        request["conditioning_tasks"] = rng.integers(0, n_tasks, size=n_d).astype(np.uint32)
    elif mode == "empty":
        request["conditioning_states"] = np.empty((0, d_s), np.float32)
        request["conditioning_tasks"] = np.empty(0, np.uint32)
    request["kernel"] = KERNELS[(i // 2) % len(KERNELS)]
    request["state_lengthscale"] = float(rng.choice([0.7, 1.0, 1.5]))
    request["task_lengthscale"] = float(rng.choice([0.6, 1.0]))
    _common(rng, i, n_tasks, request)
    if i % 5 == 4:  # the integrator's settings: sigma_p^2 = 4, rho^2 = 0.01
        request["prior_var"], request["noise_var"] = 4.0, 0.01
    elif rng.random() < 0.3:
        request["prior_var"] = float(rng.choice([0.5, 2.0]))
    return request


def separated(make, reference, seed: int, i: int) -> tuple[dict[str, Any], ReferenceResult]:
    """Draw requests of case ``i`` until the reference is clear of near-ties."""
    for attempt in range(200):
        request = make(seed * 1000 + attempt, i)
        ref = reference(**request)
        if well_separated(ref, request["objective"]):
            return request, ref
    raise RuntimeError(f"no well-separated request for case {i}")


@pytest.fixture(scope="module")
def pool_cases():
    return [separated(random_pool_request, reference_pool, 500 + i, i) for i in range(N_CASES)]


@pytest.fixture(scope="module")
def gp_cases():
    return [separated(random_gp_request, reference_gp, 700 + i, i) for i in range(N_CASES)]


# ---------------------------------------------------------------------------------------------
# Checks


def assert_agrees(
    got: amf_selector.Ranking,
    ref: ReferenceResult,
    *,
    kind: str,
    where: str,
    prior_var: float | None = None,
) -> None:
    """Order, picks, scores (1e-4 relative), diagnostics and ESS against the reference."""
    tag = f"[{where}] "
    assert got.tasks.tolist() == ref.tasks.tolist(), (
        f"{tag}ranking differs: got {got.ranking}, reference {ref.ranking}"
    )
    assert got.picks.tolist() == ref.picks, f"{tag}picks {got.picks.tolist()} vs {ref.picks}"
    scale = float(np.max(np.abs(ref.scores), initial=0.0))
    atol = SCORE_RTOL * 1e-2 * scale
    np.testing.assert_allclose(
        got.scores, ref.scores, rtol=SCORE_RTOL, atol=atol, err_msg=f"{tag}scores"
    )
    nonzero = np.abs(ref.scores) > atol
    if nonzero.any():
        rel = np.abs(got.scores[nonzero] - ref.scores[nonzero]) / np.abs(ref.scores[nonzero])
        WORST[kind] = max(WORST[kind], float(rel.max()))
    diag = got.diagnostics
    assert diag.n_targets.tolist() == ref.n_targets.tolist(), f"{tag}n_targets"
    np.testing.assert_allclose(
        diag.mean_posterior_variance,
        ref.mean_posterior_variance,
        rtol=SCORE_RTOL,
        atol=1e-7,
        err_msg=f"{tag}mean posterior variances",
    )
    assert ref.effective_sample_size is not None
    np.testing.assert_allclose(
        diag.effective_sample_size, ref.effective_sample_size, rtol=1e-9, err_msg=f"{tag}ESS"
    )
    if kind == "gp":
        assert got.feature_rank is not None and got.feature_rank >= 1
        bound = 1e-10 * (1.0 if prior_var is None else prior_var)
        assert 0.0 <= got.kernel_residual <= bound, f"{tag}residual {got.kernel_residual}"
    else:
        assert got.feature_rank is None and math.isnan(got.kernel_residual)


def run_offline(selector_bin, tmp_path, request, *, kind, name="request"):
    npz = tmp_path / f"{name}.npz"
    out = tmp_path / f"{name}.json"
    amf_selector.save_request(npz, kind=kind, **request)
    proc = subprocess.run(
        [str(selector_bin), "rank", "--input", str(npz), "--output", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, f"offline rank failed ({proc.returncode}): {proc.stderr}"
    return amf_selector.Ranking.from_dict(json.loads(out.read_text()))


def describe(request) -> str:
    shapes = {k: np.shape(v) for k, v in request.items() if isinstance(v, np.ndarray)}
    scalars = {k: v for k, v in request.items() if not isinstance(v, np.ndarray)}
    return f"{scalars} {shapes}"


# ---------------------------------------------------------------------------------------------
# Agreement


def test_cases_cover_the_grid(pool_cases, gp_cases):
    for cases, conditioning in ((pool_cases, "conditioning"), (gp_cases, "conditioning_states")):
        requests = [r for r, _ in cases]
        assert {r["objective"] for r in requests} == set(OBJECTIVES)
        assert {r["temperature"] for r in requests} == set(TEMPERATURES)
        assert {r["max_proxies"] for r in requests} == set(MAX_PROXIES)
        assert {r.get("batch_size") for r in requests} == {1, 3}
        modes = {
            "absent" if conditioning not in r else ("empty" if not len(r[conditioning]) else "x")
            for r in requests
        }
        assert modes == {"absent", "empty", "x"}
    n_tasks = {r["pool_embeddings"].shape[0] for r, _ in pool_cases}
    assert n_tasks == set(TASKS)
    assert {r["kernel"] for r, _ in gp_cases} == set(KERNELS)
    assert {r["pool_states"].shape[1] for r, _ in gp_cases} == set(STATE_DIMS)


@pytest.mark.parametrize("i", range(N_CASES))
def test_pool_service_agrees_with_reference(client, pool_cases, i):
    request, ref = pool_cases[i]
    got = client.rank_pool(**request)
    assert_agrees(got, ref, kind="pool", where=f"pool {i}: {describe(request)}")


@pytest.mark.parametrize("i", range(N_CASES))
def test_gp_service_agrees_with_reference(client, gp_cases, i):
    request, ref = gp_cases[i]
    got = client.rank_gp(**request)
    where = f"gp {i}: {describe(request)}"
    assert_agrees(got, ref, kind="gp", where=where, prior_var=request.get("prior_var"))


@pytest.mark.parametrize("i", range(0, N_CASES, 2))
def test_pool_offline_cli_agrees_with_reference(selector_bin, tmp_path, pool_cases, i):
    request, ref = pool_cases[i]
    got = run_offline(selector_bin, tmp_path, request, kind="pool")
    assert_agrees(got, ref, kind="pool", where=f"offline pool {i}: {describe(request)}")


@pytest.mark.parametrize("i", range(1, N_CASES, 2))
def test_gp_offline_cli_agrees_with_reference(selector_bin, tmp_path, gp_cases, i):
    request, ref = gp_cases[i]
    got = run_offline(selector_bin, tmp_path, request, kind="gp")
    where = f"offline gp {i}: {describe(request)}"
    assert_agrees(got, ref, kind="gp", where=where, prior_var=request.get("prior_var"))


def test_npz_round_trip_of_pool_and_gp_requests(tmp_path, pool_cases, gp_cases):
    for kind, (request, _) in (("pool", pool_cases[4]), ("gp", gp_cases[5])):
        path = tmp_path / f"{kind}.npz"
        amf_selector.save_request(path, kind=kind, **request)
        loaded = amf_selector.load_request(path)
        assert loaded.pop("kind") == kind
        assert set(loaded) == set(request), (sorted(loaded), sorted(request))
        for key, value in request.items():
            if isinstance(value, np.ndarray):
                np.testing.assert_array_equal(loaded[key], value)
                assert loaded[key].shape == value.shape
            else:
                assert loaded[key] == value, key


def test_worst_relative_error_is_reported(pool_cases, gp_cases):
    # Runs after the agreement tests in file order; prints what they measured.
    print(f"\nworst relative score error vs reference: {WORST}")
    assert all(v <= SCORE_RTOL for v in WORST.values())


# ---------------------------------------------------------------------------------------------
# Adversarial requests


def _one_hot_pool(rng, n_tasks, gap):
    """One trajectory per task, each `gap` nats less likely under every other task."""
    lengths = rng.integers(2, 5, size=n_tasks)
    loglik = -gap * (1.0 + rng.random((n_tasks, n_tasks)))
    np.fill_diagonal(loglik, 0.0)
    return {
        "pool_traj": np.repeat(np.arange(n_tasks), lengths).astype(np.uint32),
        "traj_task": np.arange(n_tasks, dtype=np.uint32),
        "traj_loglik": loglik.astype(np.float32),
    }


@pytest.mark.parametrize("temperature", [1.0, 1e-3])
def test_loglik_gaps_in_the_thousands(client, selector_bin, tmp_path, temperature):
    rng = np.random.default_rng(42)
    n_seen, d = 4, 6
    request = _one_hot_pool(rng, n_seen, gap=3000.0)
    n_states = request["pool_traj"].shape[0]
    # One more task that no trajectory was demonstrated for: its weights go to the least
    # unlikely trajectory (one-hot at tau = 1, spread out when tempered).
    unseen = -3000.0 - 1000.0 * rng.permutation(n_seen)[:, None]
    request["traj_loglik"] = np.hstack([request["traj_loglik"], unseen]).astype(np.float32)
    request["pool_embeddings"] = rng.normal(size=(n_seen + 1, n_states, d)).astype(np.float32)
    request.update(objective="amf", batch_size=3, temperature=temperature)
    ref = reference_pool(**request)
    w, ess = reference_importance_weights(request["traj_loglik"], request["traj_task"], temperature)
    if temperature == 1.0:
        np.testing.assert_array_equal(ess, np.ones(n_seen + 1))  # one-hot
        assert set(np.unique(w)) == {0.0, 1.0}
    else:
        assert np.all(ess > 1.01) and ess[-1] > 2 and np.all(ess < n_seen + 1e-9)  # spread out
    answers = (
        client.rank_pool(**request),
        run_offline(selector_bin, tmp_path, request, kind="pool"),
    )
    for got in answers:
        assert_agrees(got, ref, kind="pool", where=f"gaps, tau={temperature}")
        np.testing.assert_allclose(got.diagnostics.effective_sample_size, ess, rtol=1e-12)

    # The same pool as a GP request, with the integrator's sigma_p^2 and rho^2.
    gp_request = {k: v for k, v in request.items() if k != "pool_embeddings"}
    gp_request["pool_states"] = rng.normal(size=(n_states, 2)).astype(np.float32)
    angles = np.linspace(0, 2 * math.pi, n_seen + 1, endpoint=False)
    gp_request["task_features"] = np.stack([np.cos(angles), np.sin(angles)], 1)
    gp_request.update(prior_var=4.0, noise_var=0.01)
    got = client.rank_gp(**gp_request)
    where = f"gp gaps, tau={temperature}"
    assert_agrees(got, reference_gp(**gp_request), kind="gp", where=where, prior_var=4.0)


def test_cold_start_from_rollouts_ignores_the_pool_as_conditioning(client):
    request = random_pool_request(11, 2)
    d = request["pool_embeddings"].shape[2]
    default = client.rank_pool(**request | {"objective": "vtl"})
    cold = client.rank_pool(**request | {"objective": "vtl", "conditioning": np.empty((0, d))})
    also_cold = client.rank_pool(**request | {"objective": "vtl", "conditioning": []})
    assert cold.ranking == also_cold.ranking
    # Without conditioning every target is at its prior variance: at least as uncertain.
    v_cold = cold.diagnostics.mean_posterior_variance
    v_default = default.diagnostics.mean_posterior_variance
    assert np.all(v_cold >= v_default - 1e-9)
    assert not np.allclose(v_cold, v_default)


# ---------------------------------------------------------------------------------------------
# Bad input


def _pool_base():
    rng = np.random.default_rng(0)
    return {
        "pool_embeddings": rng.normal(size=(3, 5, 4)).astype(np.float32),
        "pool_traj": np.array([0, 0, 1, 2, 2], np.uint32),
        "traj_task": np.array([0, 1, 2], np.uint32),
        "traj_loglik": rng.normal(size=(3, 3)).astype(np.float32),
    }


def _gp_base():
    request = _pool_base()
    del request["pool_embeddings"]
    rng = np.random.default_rng(1)
    request["pool_states"] = rng.normal(size=(5, 2)).astype(np.float32)
    request["task_features"] = rng.normal(size=(3, 2)).astype(np.float32)
    return request


BAD_POOL = [
    ("pool_traj", {"pool_traj": np.array([0, 1, 0, 2, 2])}, "bad_shape", "non-decreasing"),
    ("pool_traj", {"pool_traj": np.array([0, 0, 0, 2, 2])}, "bad_shape", "trajectory 1 has no"),
    ("pool_traj", {"pool_traj": np.array([0, 0, 1, 1, 1])}, "bad_shape", "2..3 have no"),
    ("pool_traj", {"pool_traj": np.array([0, 0, 1, 2, 3])}, "out_of_range", "3 trajectories"),
    ("pool_traj", {"pool_traj": np.array([0, 1, 2])}, "bad_shape", "length 5"),
    ("traj_task", {"traj_task": np.array([0, 1, 3])}, "out_of_range", "n_tasks is 3"),
    ("traj_loglik", {"traj_loglik": np.zeros((3, 2))}, "bad_shape", "[3, 3]"),
    ("traj_loglik", {"traj_loglik": np.array([[0, 1, np.nan]] * 3)}, "non_finite", "NaN"),
    ("traj_loglik", {"traj_loglik": np.array([[0, 1, -np.inf]] * 3)}, "non_finite", "inf"),
    ("task_weights", {"task_weights": np.array([1.0, -0.5, 1.0])}, "negative_value", "≥ 0"),
    ("task_weights", {"task_weights": np.zeros(3)}, "bad_parameter", "all 0"),
    ("task_weights", {"task_weights": np.ones(2)}, "bad_shape", "length 3"),
    ("conditioning", {"conditioning": np.ones((2, 3))}, "bad_shape", "pool_embeddings have d = 4"),
    ("conditioning", {"conditioning": np.full((2, 4), np.inf)}, "non_finite", "inf"),
    ("pool_embeddings", {"pool_embeddings": np.full((3, 5, 4), np.nan)}, "non_finite", "NaN"),
    ("task_counts", {"task_counts": np.zeros(2, np.uint32)}, "bad_shape", "length 3"),
    ("temperature", {"temperature": -1.0}, "bad_parameter", "finite and > 0"),
    ("temperature", {"temperature": math.inf}, "bad_parameter", "finite and > 0"),
]


@pytest.mark.parametrize(("field", "change", "code", "text"), BAD_POOL)
def test_bad_pool_requests_name_the_field(client, field, change, code, text):
    with pytest.raises(amf_selector.RequestRejected) as info:
        client.rank_pool(**(_pool_base() | change))
    err = info.value
    assert (err.code, err.field) == (code, field), err
    assert text in err.message, err.message
    assert field in err.message or field == "temperature", err.message


BAD_GP = [
    ("pool_states", {"pool_states": np.full((5, 2), np.nan)}, "non_finite", "NaN"),
    ("pool_traj", {"pool_states": np.ones((4, 2))}, "bad_shape", "length 4"),
    ("task_features", {"task_features": np.ones((3, 2)) * np.inf}, "non_finite", "inf"),
    (
        "conditioning_states",
        {"conditioning_states": np.ones((2, 3)), "conditioning_tasks": [0, 1]},
        "bad_shape",
        "pool_states have d = 2",
    ),
    (
        "conditioning_tasks",
        {"conditioning_states": np.ones((2, 2)), "conditioning_tasks": [0, 3]},
        "out_of_range",
        "n_tasks is 3",
    ),
    (
        "conditioning_tasks",
        {"conditioning_states": np.ones((2, 2)), "conditioning_tasks": [0]},
        "bad_shape",
        "length 2",
    ),
    ("state_lengthscale", {"state_lengthscale": -1.0}, "bad_parameter", "finite and > 0"),
    ("task_lengthscale", {"task_lengthscale": math.nan}, "bad_parameter", "finite and > 0"),
    ("traj_loglik", {"traj_loglik": np.full((3, 3), np.nan)}, "non_finite", "NaN"),
]


@pytest.mark.parametrize(("field", "change", "code", "text"), BAD_GP)
def test_bad_gp_requests_name_the_field(client, field, change, code, text):
    with pytest.raises(amf_selector.RequestRejected) as info:
        client.rank_gp(**(_gp_base() | change))
    err = info.value
    assert (err.code, err.field) == (code, field), err
    assert text in err.message, err.message


def test_unencodable_pool_and_gp_inputs_are_refused_by_the_client(client):
    with pytest.raises(ValueError, match=r"pool_embeddings must be a float32 array of shape \(T"):
        client.rank_pool(**(_pool_base() | {"pool_embeddings": np.ones((3, 5))}))
    with pytest.raises(ValueError, match="conditioning_states needs conditioning_tasks"):
        client.rank_gp(**(_gp_base() | {"conditioning_states": np.ones((1, 2))}))
    with pytest.raises(ValueError, match="unknown Kernel 'cosine'"):
        client.rank_gp(**(_gp_base() | {"kernel": "cosine"}))
    with pytest.raises(ValueError, match="temperature = 0 cannot be sent"):
        client.rank_pool(**(_pool_base() | {"temperature": 0.0}))
    with pytest.raises(ValueError, match=r"max_proxies must be in \[0, "):
        client.rank_pool(**(_pool_base() | {"max_proxies": -1}))


def test_selector_keeps_serving_after_bad_pool_requests(client):
    for _, change, _, _ in BAD_POOL[:5]:
        with pytest.raises(amf_selector.RequestRejected):
            client.rank_pool(**(_pool_base() | change))
    assert client.rank_pool(**_pool_base()).tasks.size == 3
    assert client.rank_gp(**_gp_base()).feature_rank is not None


def test_offline_cli_rejects_an_unknown_kind(selector_bin, tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, kind=np.array("wizard"), **_pool_base())
    proc = subprocess.run(
        [str(selector_bin), "rank", "--input", str(path), "--output", "-"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0
    assert "kind" in proc.stderr and "wizard" in proc.stderr, proc.stderr


@pytest.mark.parametrize("kernel", KERNELS)
def test_gp_features_truncate_on_a_dense_pool(client, kernel):
    """Smooth trajectories of many nearby states: fewer RBF features than pairs, same answer.

    (Matern-5/2 spectra decay polynomially: to 1e-10 it usually needs every pair.)
    """
    rng = np.random.default_rng(8)
    n_tasks, n_traj, length = 3, 10, 16
    t = np.linspace(0, 1, length)
    starts = rng.normal(scale=0.5, size=(n_traj, 1, 2))
    goals = rng.normal(scale=1.0, size=(n_traj, 1, 2))
    states = (starts + (goals - starts) * t[None, :, None]).reshape(-1, 2).astype(np.float32)
    traj_task = rng.integers(0, n_tasks, size=n_traj).astype(np.uint32)
    loglik = -np.abs(rng.normal(scale=3.0, size=(n_traj, n_tasks)))
    loglik[np.arange(n_traj), traj_task] = 0.0
    angles = 2 * math.pi * np.arange(n_tasks) / n_tasks
    request = {
        "pool_states": states,
        "task_features": np.stack([np.cos(angles), np.sin(angles)], 1).astype(np.float32),
        "pool_traj": np.repeat(np.arange(n_traj), length).astype(np.uint32),
        "traj_task": traj_task,
        "traj_loglik": loglik.astype(np.float32),
        "kernel": kernel,
        "state_lengthscale": 1.5,
        "task_lengthscale": 0.6,
        "prior_var": 4.0,
        "noise_var": 0.01,
        "batch_size": 2,
        "max_proxies": 2,
    }
    got = client.rank_gp(**request)
    n_pairs = n_tasks * states.shape[0]
    assert got.feature_rank is not None and 1 <= got.feature_rank <= n_pairs
    if kernel == "rbf":
        assert got.feature_rank < n_pairs // 2, got.feature_rank
        assert 0.0 < got.kernel_residual <= 4e-10
    ref = reference_gp(**request)
    assert well_separated(ref, "amf")
    assert_agrees(got, ref, kind="gp", where=f"dense {kernel}", prior_var=4.0)


def test_engine_failures_name_the_pool_and_gp_fields(client):
    # Normalising by a zero mean squared norm: the engine's `targets` is the pool's embeddings.
    zeros = _pool_base() | {"pool_embeddings": np.zeros((3, 5, 4), np.float32)}
    with pytest.raises(amf_selector.RequestRejected) as info:
        client.rank_pool(**zeros)
    assert (info.value.code, info.value.field) == ("bad_parameter", "pool_embeddings")
    assert client.rank_pool(**zeros | {"normalize": False}).tasks.size == 3
    # sqrt(prior_var) does not fit the f32 features.
    with pytest.raises(amf_selector.RequestRejected) as info:
        client.rank_gp(**(_gp_base() | {"prior_var": 1e80}))
    assert (info.value.code, info.value.field) == ("numerical", "prior_var"), info.value


def test_kernel_and_kind_codes():
    from amf_selector import wire

    assert wire.Kernel.table() == {"rbf": 0, "matern52": 1}
    assert wire.Kind.table() == {
        "rank": 1,
        "ping": 2,
        "pool": 3,
        "gp": 4,
        "session_open": 5,
        "session_append": 6,
        "session_rank": 7,
        "session_close": 8,
        "shard_open": 9,
        "shard_pool_open": 10,
        "shard_step": 11,
        "shard_close": 12,
    }
    header = wire.RequestHeader()
    assert wire.RequestHeader.kernel.offset == 76
    assert wire.RequestHeader.payload_bytes.offset == 96
    assert header.state_lengthscale == header.task_lengthscale == 0.0
