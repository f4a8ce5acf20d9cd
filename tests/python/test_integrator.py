"""The 2D-integrator demo: environment, expert, GP policy, request building, end to end.

The end-to-end tests run against the real selector binary (``rank_gp``); the numpy reference
backend of the demo is tested on its own, and agreement between the two is checked on the
requests the demo actually sends.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

import amf_selector
from amf_selector.demo import integrator as demo
from amf_selector.demo._reference import reference_rank_gp
from amf_selector.demo._report import bootstrap_mean_ci, format_table

HAS_RANK_GP = hasattr(amf_selector.Client, "rank_gp")
needs_rank_gp = pytest.mark.skipif(
    not HAS_RANK_GP, reason="amf_selector.Client.rank_gp (GP requests) is not available yet"
)


@pytest.fixture(scope="module")
def env() -> demo.PointMass:
    return demo.PointMass()


@pytest.fixture(scope="module")
def expert_demos(env: demo.PointMass) -> demo.Trajectories:
    """Return four demonstrations of every task."""
    return demo.PDExpert(env).demonstrate(np.repeat(np.arange(env.n_tasks), 4), _rng(1))


@pytest.fixture(scope="module")
def full_policy(env: demo.PointMass, expert_demos: demo.Trajectories) -> demo.GPPolicy:
    """Return a GP policy trained on two demonstrations of every task."""
    keep = np.arange(len(expert_demos)) % 4 < 2
    return _fit(env, _select(expert_demos, keep))


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def _select(traj: demo.Trajectories, keep: np.ndarray) -> demo.Trajectories:
    return demo.Trajectories(
        traj.states[keep], traj.actions[keep], traj.final[keep], traj.tasks[keep]
    )


def _fit(env: demo.PointMass, demos: demo.Trajectories, stride: int = 4) -> demo.GPPolicy:
    s, a = demos.subsample(stride)
    policy = demo.GPPolicy(env.task_features)
    return policy.fit(s.reshape(-1, 4), np.repeat(demos.tasks, s.shape[1]), a.reshape(-1, 2))


# ------------------------------------------------------------------------------------------------
# Environment and expert


def test_tasks_lie_on_the_unit_circle(env):
    assert env.task_features.shape == (12, 2)
    np.testing.assert_allclose(np.linalg.norm(env.task_features, axis=1), 1.0)
    np.testing.assert_allclose(env.goals, env.task_features)
    angles = np.arctan2(env.task_features[:, 1], env.task_features[:, 0]) % (2 * np.pi)
    np.testing.assert_allclose(np.diff(angles), 2 * np.pi / 12, atol=1e-12)
    assert demo.PointMass(demo.EnvConfig(n_tasks=5)).task_features.shape == (5, 2)


def test_double_integrator_dynamics(env):
    dt = env.config.dt
    x = np.array([[0.1, -0.2, 0.5, 1.0]])
    # No action: constant velocity.
    np.testing.assert_allclose(env.step(x, np.zeros((1, 2))), [[0.15, -0.1, 0.5, 1.0]])
    # Constant acceleration from rest: p = a t^2 / 2, v = a t, exactly (zero-order hold).
    state = np.zeros((1, 4))
    a = np.array([[1.0, -2.0]])
    for _ in range(10):
        state = env.step(state, a)
    t = 10 * dt
    np.testing.assert_allclose(state, [[0.5 * t * t, -t * t, t, -2 * t]], atol=1e-12)
    # Actions are clipped per axis.
    big = env.step(np.zeros((1, 4)), np.array([[100.0, -100.0]]))
    limit = env.config.action_limit
    np.testing.assert_allclose(big[0, 2:], [limit * dt, -limit * dt])


def test_rollout_shapes_and_reward(env):
    tasks = np.array([0, 3, 6])
    initial = env.initial_states(3, _rng(0))
    assert np.all(np.abs(initial) < 0.5)
    traj = env.rollout(lambda s, c: np.zeros((s.shape[0], 2)), tasks, initial)
    horizon = env.config.horizon
    assert traj.states.shape == (3, horizon, 4) and traj.actions.shape == (3, horizon, 2)
    np.testing.assert_allclose(traj.states[:, 0], initial)
    # Standing still near the origin: distance ~1 to every goal, never a success.
    np.testing.assert_allclose(env.reward(traj.final, tasks), -1.0, atol=0.3)
    assert not env.success(traj).any()
    s, a = traj.subsample(4)
    assert s.shape == (3, horizon // 4, 4) and a.shape == (3, horizon // 4, 2)


def test_expert_succeeds_on_every_task(env):
    expert = demo.PDExpert(env)
    traj = expert.demonstrate(np.repeat(np.arange(env.n_tasks), 25), _rng(2))
    success = env.success(traj)
    assert success.mean() >= 0.99, f"expert success {success.mean():.3f}"
    assert env.distance(traj.final, traj.tasks).max() < env.config.success_threshold
    # The demonstrated actions are the PD law plus the configured noise.
    residual = traj.actions - expert.act(
        traj.states.reshape(-1, 4), np.repeat(traj.tasks, env.config.horizon)
    ).reshape(traj.actions.shape)
    assert abs(residual.std() - env.config.expert_noise) < 0.01


def test_success_threshold_is_configurable():
    strict = demo.PointMass(demo.EnvConfig(success_threshold=1e-4))
    traj = demo.PDExpert(strict).demonstrate(np.arange(12), _rng(3))
    assert strict.success(traj).mean() < 0.5


# ------------------------------------------------------------------------------------------------
# GP policy


def test_gp_policy_fits_the_expert(env, expert_demos, full_policy):
    expert = demo.PDExpert(env)
    train = _select(expert_demos, np.arange(len(expert_demos)) % 4 < 2)
    s, a = train.subsample(4)
    states, tasks = s.reshape(-1, 4), np.repeat(train.tasks, s.shape[1])
    mean, var = full_policy.predict(states, tasks)
    # On its training states the policy reproduces the noisy labels to the noise level ...
    assert np.sqrt(np.mean((mean - a.reshape(-1, 2)) ** 2)) < 2 * env.config.expert_noise
    # ... and the expert's noise-free actions.
    assert np.sqrt(np.mean((mean - expert.act(states, tasks)) ** 2)) < 0.1
    assert np.all(var < 0.05)
    # Held-out expert states of the same tasks: still close.
    test = _select(expert_demos, np.arange(len(expert_demos)) % 4 >= 2)
    ts = test.states.reshape(-1, 4)
    tt = np.repeat(test.tasks, env.config.horizon)
    assert np.sqrt(np.mean((full_policy.act(ts, tt) - expert.act(ts, tt)) ** 2)) < 0.15
    # Trained on every task, the policy succeeds almost everywhere.
    tasks_eval = np.repeat(np.arange(env.n_tasks), 5)
    rate = demo.evaluate(env, full_policy, env.initial_states(60, _rng(4)), tasks_eval)
    assert rate.mean() >= 0.95, rate


def test_gp_policy_does_nothing_far_from_its_data(env, expert_demos):
    only_task0 = _fit(env, _select(expert_demos, expert_demos.tasks == 0))
    states = env.initial_states(20, _rng(5))
    mean, var = only_task0.predict(states, np.full(20, 6))  # the opposite goal
    assert np.abs(mean).max() < 0.1
    np.testing.assert_allclose(var, only_task0.prior_var, rtol=1e-2)
    # With no data at all: zero mean, prior variance.
    empty = demo.GPPolicy(env.task_features).fit(np.zeros((0, 4)), np.zeros(0), np.zeros((0, 2)))
    np.testing.assert_allclose(empty.act(states, np.zeros(20, int)), 0.0)


def test_log_likelihood_is_finite_and_highest_for_the_true_task(env, expert_demos, full_policy):
    held_out = _select(expert_demos, np.arange(len(expert_demos)) % 4 >= 2)
    s, a = held_out.subsample(4)
    loglik = full_policy.log_likelihood(s, a)
    assert loglik.shape == (len(held_out), env.n_tasks)
    assert np.all(np.isfinite(loglik))
    np.testing.assert_array_equal(np.argmax(loglik, axis=1), held_out.tasks)
    # It is the sum of per-state Gaussian log-densities.
    mean, var = full_policy.predict(s[0], np.full(s.shape[1], 5))
    total = var + full_policy.noise_var
    direct = -0.5 * np.sum((a[0] - mean) ** 2 / total[:, None] + np.log(2 * np.pi * total)[:, None])
    np.testing.assert_allclose(loglik[0, 5], direct, rtol=1e-9)


def test_build_request_shapes(env, expert_demos, full_policy):
    config = demo.ExperimentConfig(proxies="rollouts")
    counts = np.bincount(expert_demos.tasks, minlength=12)
    req = demo.build_request(
        config, env, full_policy, expert_demos, counts, strategy="amf", rng=_rng(6), seed=7
    )
    n_pool = len(expert_demos) + 12 * config.rollouts_per_task
    length = env.config.horizon // config.subsample
    assert req["pool_states"].shape == (n_pool * length, 4)
    assert req["pool_states"].dtype == np.float32
    assert req["pool_traj"].dtype == np.uint32 and np.all(np.diff(req["pool_traj"]) >= 0)
    assert req["traj_task"].shape == (n_pool,)
    assert req["traj_loglik"].shape == (n_pool, 12)
    assert np.all(np.isfinite(req["traj_loglik"]))
    assert req["conditioning_states"].shape == (len(expert_demos) * length, 4)
    np.testing.assert_array_equal(req["conditioning_tasks"], np.repeat(expert_demos.tasks, length))
    np.testing.assert_array_equal(req["task_counts"], counts)
    pool_only = demo.build_request(
        demo.ExperimentConfig(proxies="pool"),
        env,
        full_policy,
        expert_demos,
        counts,
        strategy="amf",
        rng=_rng(6),
        seed=7,
    )
    assert pool_only["traj_task"].shape == (len(expert_demos),)


# ------------------------------------------------------------------------------------------------
# The loop with the numpy reference ranker


def test_reference_baselines():
    rng = _rng(8)
    req = {
        "pool_states": rng.normal(size=(20, 4)).astype(np.float32),
        "task_features": demo.PointMass().task_features.astype(np.float32),
        "pool_traj": np.repeat(np.arange(4), 5).astype(np.uint32),
        "traj_task": np.array([0, 1, 2, 3], np.uint32),
        "traj_loglik": rng.normal(size=(4, 12)).astype(np.float32),
    }
    counts = np.array([3, 0, 2, 0, 5, 5, 5, 5, 5, 5, 5, 1])
    rebalance = reference_rank_gp(**req, objective="rebalance", task_counts=counts, batch_size=4)
    assert rebalance.picks.tolist() == [1, 3, 1, 3]
    uniform = reference_rank_gp(**req, objective="uniform", batch_size=50, seed=3)
    assert len(set(uniform.picks.tolist())) > 6
    amf = reference_rank_gp(**req, objective="amf", batch_size=2, prior_var=4.0, noise_var=0.01)
    assert np.all(np.isfinite(amf.scores)) and amf.picks.shape == (2,)
    np.testing.assert_allclose(amf.effective_sample_size.min() >= 1.0, True)


def test_run_one_with_reference(env):
    config = demo.ExperimentConfig(rounds=3, eval_episodes=4)
    result = demo.run_one(config, 3, "rebalance", 0, reference_rank_gp)
    assert [p for (p,) in result.picks] == [3, 4, 5]
    assert len(result.success) == 4 and all(0.0 <= s <= 1.0 for s in result.success)
    # Common random numbers: the same seed gives the same start whatever the strategy.
    other = demo.run_one(config, 3, "amf", 0, reference_rank_gp)
    assert other.success[0] == result.success[0]
    # Only the first 3 goals were demonstrated before fine-tuning.
    assert 0.1 < result.success[0] < 0.5


def test_batches_of_demonstrations():
    config = demo.ExperimentConfig(rounds=2, batch_size=2, eval_episodes=2)
    result = demo.run_one(config, 3, "rebalance", 0, reference_rank_gp)
    assert result.picks == [[3, 4], [5, 6]]
    assert len(result.success) == 3


def test_main_with_numpy_backend(tmp_path):
    out = tmp_path / "out"
    code = demo.main(
        ["--out", str(out), "--backend", "numpy", "--coverage", "3", "--seeds", "2"]
        + ["--rounds", "2", "--workers", "1", "--quiet", "--eval-episodes", "3"]
    )
    assert code == 0
    _check_results(out, coverages=[3], seeds=2, rounds=2)


def test_report_helpers():
    samples = _rng(9).normal(size=(50, 3))
    low, high = bootstrap_mean_ci(samples)
    assert np.all(low < samples.mean(0)) and np.all(samples.mean(0) < high)
    one_low, one_high = bootstrap_mean_ci(samples[:1])
    np.testing.assert_array_equal(one_low, one_high)
    runs = [
        {"coverage": 3, "strategy": s, "auc": a, "per_seed": [{"seed": 0, "auc": a}]}
        for s, a in (("amf", 0.9), ("uniform", 0.7))
    ]
    table = format_table(runs, ["amf", "uniform"])
    assert "+0.200" in table
    header, rule, row = table.splitlines()  # a Markdown table: header, rule, one row
    cells = [c.strip() for c in header.strip("|").split("|")]
    assert cells == ["coverage", "amf", "uniform", "amf-uniform [90% CI]"]
    assert set(rule) <= set("|-: ")
    assert [c.strip() for c in row.strip("|").split("|")][:3] == ["3", "0.900", "0.700"]


def test_bootstrap_interval_matches_a_brute_force_percentile_bootstrap():
    """The percentile bootstrap (scipy) agrees with resampling seeds by hand (numpy)."""
    rng = _rng(11)
    for samples in (rng.normal(size=(5, 4)), rng.exponential(size=(12, 2)), rng.normal(size=(3,))):
        low, high = bootstrap_mean_ci(samples, level=0.9, n_boot=20_000, seed=3)
        n = samples.shape[0]
        means = samples[rng.integers(0, n, size=(20_000, n))].mean(axis=1)
        ref_low, ref_high = np.quantile(means, [0.05, 0.95], axis=0)
        spread = samples.std(axis=0) / np.sqrt(n)
        np.testing.assert_allclose(low, ref_low, atol=0.05 * spread.max() + 1e-12)
        np.testing.assert_allclose(high, ref_high, atol=0.05 * spread.max() + 1e-12)
        assert np.all(low <= samples.mean(axis=0)) and np.all(samples.mean(axis=0) <= high)


def test_blas_threads_limits_and_restores():
    handles = demo._blas_handles()
    before = [int(get()) for _, get in handles]
    with demo.blas_threads(1) as limited:
        assert limited == bool(handles)
        assert all(int(get()) == 1 for _, get in handles)
    assert [int(get()) for _, get in handles] == before


def test_help_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "amf_selector.demo.integrator", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0
    for option in ("--out", "--full", "--coverage", "--seeds", "--rounds", "--instance"):
        assert option in proc.stdout


# ------------------------------------------------------------------------------------------------
# Against the real selector


def _check_results(out, *, coverages, seeds, rounds, strategies=demo.STRATEGIES):
    data = json.loads((out / "results.json").read_text())
    assert set(data) >= {"runs", "config", "timings"}
    runs = data["runs"]
    assert len(runs) == len(coverages) * len(strategies)
    assert {(r["coverage"], r["strategy"]) for r in runs} == {
        (k, s) for k in coverages for s in strategies
    }
    for run in runs:
        assert {"coverage", "strategy", "curve", "auc", "seeds"} <= set(run)
        assert isinstance(run["coverage"], int) and run["seeds"] == seeds
        assert len(run["curve"]) == rounds
        assert all(0.0 <= v <= 1.0 for v in run["curve"])
        assert run["auc"] == pytest.approx(np.mean(run["curve"]), abs=1e-5)
        assert len(run["per_seed"]) == seeds
    assert (out / "success.png").stat().st_size > 1000


@needs_rank_gp
def test_end_to_end_against_running_selector(tmp_path, selector):
    start = time.monotonic()
    out = tmp_path / "out"
    code = demo.main(
        ["--out", str(out), "--instance", selector, "--coverage", "3", "--seeds", "1"]
        + ["--rounds", "3", "--workers", "1", "--quiet", "--eval-episodes", "4"]
    )
    assert code == 0
    _check_results(out, coverages=[3], seeds=1, rounds=3)
    assert time.monotonic() - start < 60


@needs_rank_gp
def test_end_to_end_starts_its_own_selector(tmp_path, selector_bin):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "amf_selector.demo.integrator", "--out", str(out)]
        + ["--selector-bin", str(selector_bin), "--coverage", "2", "--seeds", "2"]
        + ["--rounds", "2", "--workers", "2", "--eval-episodes", "3"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "amf-uniform" in proc.stdout
    _check_results(out, coverages=[2], seeds=2, rounds=2)


@needs_rank_gp
@pytest.mark.parametrize("proxies", ["pool", "rollouts"])
@pytest.mark.parametrize("objective", ["amf", "vtl", "uniform", "rebalance"])
def test_selector_agrees_with_reference_on_demo_requests(client, env, objective, proxies):
    """The selector's answers to the demo's requests are those of the numpy reference."""
    config = demo.ExperimentConfig(batch_size=3, proxies=proxies)
    expert = demo.PDExpert(env)
    for coverage, seed in ((1, 0), (3, 1), (6, 2)):
        demos = expert.demonstrate(np.repeat(np.arange(coverage), 2), _rng(100 + seed))
        policy = _fit(env, demos)
        counts = np.bincount(demos.tasks, minlength=12)
        req = demo.build_request(
            config, env, policy, demos, counts, strategy=objective, rng=_rng(seed), seed=seed
        )
        ours = client.rank_gp(**req)
        ref = reference_rank_gp(**req)
        if objective in ("uniform", "rebalance"):
            assert ours.picks.tolist() == ref.picks.tolist(), (coverage, ours, ref)
            continue
        got = dict(zip(ours.tasks.tolist(), ours.scores.tolist(), strict=True))
        want = dict(zip(ref.tasks.tolist(), ref.scores.tolist(), strict=True))
        assert set(got) == set(want)
        for task, score in want.items():
            assert got[task] == pytest.approx(score, rel=1e-3, abs=1e-6), (coverage, task)
        # Mirror-image tasks tie exactly (f32 rounding breaks the tie): compare the first pick
        # only where the reference's best score is clear.
        best, second = ref.scores[0], ref.scores[1]
        if best - second > 1e-3 * abs(best):
            assert int(ours.picks[0]) == int(ref.picks[0]), (coverage, ours, ref)


@needs_rank_gp
def test_amf_beats_uniform_in_the_most_mismatched_setting(client):
    """AMF's AUC exceeds uniform's with 1 of 12 tasks pre-trained (10 seeds, 20 rounds).

    Size: 20 runs of 20 rounds (400 selector requests), about 35 s on a loaded 2-core machine
    (most of it in the selector). Seeds 0-9 are fixed; the claim is the paired mean difference
    and its 90% bootstrap interval over those seeds, not a tuned single seed (measured: AMF
    0.80, uniform 0.62, AMF ahead on every seed).
    """
    config = demo.ExperimentConfig(proxies="pool")
    aucs: dict[str, list[float]] = {"amf": [], "uniform": []}
    with demo.blas_threads(1):
        for strategy in aucs:
            for seed in range(10):
                result = demo.run_one(config, 1, strategy, seed, client.rank_gp)
                aucs[strategy].append(float(np.mean(result.success[1:])))
    diff = np.array(aucs["amf"]) - np.array(aucs["uniform"])
    low, _ = bootstrap_mean_ci(diff)
    message = f"AMF {aucs['amf']}\nuniform {aucs['uniform']}"
    assert diff.mean() > 0.0, message
    assert low > 0.0, message
