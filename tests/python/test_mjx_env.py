"""The MJX reaching environment: physics against C MuJoCo, unequal tasks, the scripted expert."""

from __future__ import annotations

import numpy as np
import pytest

jax = pytest.importorskip("jax")
mujoco = pytest.importorskip("mujoco")
jnp = jax.numpy

from amf_selector.demo.mjx_env import ReachConfig, ReachEnv, expert_action  # noqa: E402

EPISODES = 6


@pytest.fixture(scope="module")
def env() -> ReachEnv:
    return ReachEnv()


@pytest.fixture(scope="module")
def expert_rollouts(env: ReachEnv):
    """``EPISODES`` expert episodes of every task from random starts (compiled once)."""
    tasks = np.repeat(np.arange(env.n_tasks), EPISODES)
    return env.make_expert_rollout()(tasks, jax.random.key(0)).to_numpy()


def test_tasks_have_unequal_difficulty(env):
    cfg = env.config
    distance = np.linalg.norm(env.goals, axis=1)
    np.testing.assert_allclose(distance[~env.hard], cfg.near, rtol=1e-6)
    np.testing.assert_allclose(distance[env.hard], cfg.far, rtol=1e-6)
    assert np.all(env.radius[env.hard] < env.radius[~env.hard])
    assert env.hard.sum() == env.n_tasks // 2
    np.testing.assert_array_equal(env.task_features, np.eye(env.n_tasks))
    goal_env = ReachEnv(ReachConfig(n_tasks=6, features="goal"))
    assert goal_env.task_features.shape == (6, 2) and goal_env.obs_dim == 6
    np.testing.assert_allclose(np.abs(goal_env.task_features).max(), 1.0, rtol=1e-6)
    with pytest.raises(ValueError, match="features"):
        ReachConfig(features="pixels")


def test_expert_solves_every_task(env, expert_rollouts):
    r = expert_rollouts
    ok = env.success(r.final, r.tasks)
    assert ok.all(), f"expert failed episodes of tasks {sorted(set(r.tasks[~ok].tolist()))}"
    # With a margin: the expert stops well inside even the tight radius.
    assert env.final_distance(r.final, r.tasks).max() < 0.25 * env.radius.min()
    assert r.states.shape == (len(r), env.config.horizon, 4)
    assert r.actions.shape == (len(r), env.config.horizon, 2)
    assert np.abs(r.actions).max() <= 1.0
    # Starts are random within the noise box and differ between episodes.
    starts = r.states[:, 0, :2]
    assert np.all(np.abs(starts).max(axis=1) <= env.start_noise[r.tasks] + 1e-6)
    assert np.abs(starts[env.hard[r.tasks]]).max() > 2 * env.config.start_noise  # wide box
    assert len(np.unique(np.round(starts, 6), axis=0)) == len(r)


def test_doing_nothing_fails_every_task(env, expert_rollouts):
    still = expert_rollouts.states[:, 0]
    assert not env.success(still, expert_rollouts.tasks).any()


def test_mjx_matches_c_mujoco(env, expert_rollouts):
    """Replaying the expert's actions in C MuJoCo gives the same states (qpos within 1e-5)."""
    r = expert_rollouts
    model = env.mj_model
    for episode in (0, len(r) - 1):
        data = mujoco.MjData(model)
        data.qpos[:] = r.states[episode, 0, :2]
        data.qvel[:] = r.states[episode, 0, 2:]
        for t in range(env.config.horizon):
            np.testing.assert_allclose(data.qpos, r.states[episode, t, :2], atol=1e-5)
            data.ctrl[:] = np.clip(r.actions[episode, t], -1, 1)
            mujoco.mj_step(model, data)
        np.testing.assert_allclose(data.qpos, r.final[episode, :2], atol=1e-5)


def test_expert_action_is_a_saturated_pd_controller():
    obs = jnp.array([0.0, 0.0, 0.5, 0.0, 1.0, 0.0])
    goal = jnp.array([0.1, -1.0])
    np.testing.assert_allclose(expert_action(obs, goal, 6.0, 2.0), [-0.4, -1.0], rtol=1e-6)


def test_observe_pairs_states_with_task_features(env):
    states = jnp.ones((3, 5, 4))
    obs = env.observe(states, jnp.int32(2))
    assert obs.shape == (3, 5, env.obs_dim)
    np.testing.assert_array_equal(np.asarray(obs[0, 0, 4:]), np.eye(env.n_tasks)[2])
    per_row = env.observe(jnp.zeros((2, 4)), jnp.array([1, 3]))
    np.testing.assert_array_equal(np.asarray(per_row[:, 4:]), np.eye(env.n_tasks)[[1, 3]])
