"""End to end: the MJX fine-tuning loop against the real selector process (the CLI)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

pytest.importorskip("jax")
pytest.importorskip("mujoco.mjx")

from amf_selector.demo import mjx as demo  # noqa: E402
from conftest import REPO, selector_binary  # noqa: E402


def test_cli_runs_every_strategy_against_its_own_selector(tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "AMF_SELECTOR_BIN": str(selector_binary())}
    start = time.monotonic()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "amf_selector.demo.mjx",
            "--out",
            str(out),
            "--seeds",
            "1",
            "--rounds",
            "2",
            "--tasks",
            "4",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=170,
    )
    elapsed = time.monotonic() - start
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert elapsed < 90, f"the short loop took {elapsed:.0f} s"
    record = json.loads((out / "results.json").read_text())
    runs = record["runs"]
    assert [r["strategy"] for r in runs] == list(demo.STRATEGIES)
    for run in runs:
        assert len(run["curve"]) == 2
        assert all(0.0 <= v <= 1.0 for v in run["curve"])
        assert run["auc"] == pytest.approx(sum(run["curve"]) / 2)
        assert run["seeds"] == 1
        assert sum(run["picks_per_task"]) == 2 * demo.ExperimentConfig().batch_size
        assert len(run["final_per_task"]) == 4
        assert all(0.0 < a < 1.0 for a in run["alpha_final"]) == run["adaptive_prior"]
    by_name = {r["strategy"]: r for r in runs}
    # rebalance counts the privileged pre-training demonstrations: it asks for unseen tasks.
    unseen = sorted(set(range(4)) - set(record["pretrained_tasks"]))
    assert sum(by_name["rebalance"]["picks_per_task"][t] for t in unseen) == 4
    tp = record["throughput"]
    for key in ("policy_env_steps_per_s", "embedding_rows_per_s", "selector_round_trip_ms"):
        assert tp[key] > 0
    assert 0.0 <= tp["selector_transport_share_of_round"] <= 1.0
    assert (out / "success.png").stat().st_size > 1000
    assert "AUC" in proc.stdout and "embedding rows/s" in proc.stdout
    assert len(record["per_seed"]) == len(runs)


def test_strategies_and_config_are_checked():
    with pytest.raises(ValueError, match="unknown strategies"):
        demo.ExperimentConfig(strategies=("amf", "oracle"))
    with pytest.raises(ValueError, match="rounds"):
        demo.ExperimentConfig(rounds=0)
    assert demo.ExperimentConfig().pretrained == (0, 1, 2, 3)


def test_pool_request_arrays_follow_the_contract():
    """Embeddings of (state, task) pairs, demonstrations as conditioning, log-likelihoods."""
    import jax
    import numpy as np

    from amf_selector.demo.mjx_env import ReachConfig, Rollouts
    from amf_selector.jax.policy import init_mlp_policy, mixture_log_prob

    config = demo.ExperimentConfig(env=ReachConfig(n_tasks=3, horizon=8), state_stride=4)
    worker = demo.Worker(config)
    theta = init_mlp_policy(jax.random.key(0), worker.obs_dim, 2, (8,))
    prior = init_mlp_policy(jax.random.key(1), worker.obs_dim, 2, (8,))
    policy = {"theta": theta, "prior": prior, "alpha_logit": np.array([-1.0, 0.0, 2.0])}
    rng = np.random.default_rng(0)
    m, horizon = 5, 8
    pool = Rollouts(
        states=rng.normal(size=(m, horizon, 4)).astype(np.float32),
        actions=rng.normal(size=(m, horizon, 2)).astype(np.float32),
        final=np.zeros((m, 4), np.float32),
        tasks=np.array([0, 2, 0, 1, 2], np.int32),
    )
    arrays = worker.pool_arrays(policy, pool, n_demos=3)
    states_per_traj = horizon // 4
    emb = arrays["pool_embeddings"]
    d = worker.embedder.dim(theta, (worker.obs_dim,))
    assert emb.shape == (3, m * states_per_traj, d) and emb.dtype == np.float32
    np.testing.assert_array_equal(arrays["pool_traj"], np.repeat(np.arange(m), states_per_traj))
    np.testing.assert_array_equal(arrays["traj_task"], pool.tasks)
    # Row [c, s] embeds pool state s paired with task c.
    state = pool.states[3, 4]
    obs = worker.env.observe(jax.numpy.asarray(state[None]), jax.numpy.int32(2))
    single = np.asarray(worker.embedder(theta, obs))[0]
    np.testing.assert_allclose(emb[2, 3 * 2 + 1], single, rtol=1e-5, atol=1e-6)
    # Conditioning: the states of the 3 demonstrations, each paired with its own task.
    want = np.concatenate([emb[pool.tasks[j], j * 2 : j * 2 + 2] for j in range(3)])
    np.testing.assert_array_equal(arrays["conditioning"], want)
    # traj_loglik[i, c] = sum_t log pi(a_t | s_t, c) under the acting (mixture) policy.
    ll = arrays["traj_loglik"]
    assert ll.shape == (m, 3)
    i, c = 4, 1
    obs = worker.env.observe(jax.numpy.asarray(pool.states[i]), jax.numpy.int32(c))
    ref = mixture_log_prob(
        theta, prior, jax.numpy.asarray(policy["alpha_logit"]), obs, c, pool.actions[i]
    )
    np.testing.assert_allclose(ll[i, c], float(ref.sum()), rtol=1e-5)
