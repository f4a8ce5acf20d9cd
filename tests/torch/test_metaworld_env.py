"""The Metaworld environment layer: task sets, goal modes, episodes, workers, the experts."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")

from amf_selector.demo import metaworld_env as mw  # noqa: E402
from amf_selector.demo.metaworld_env import (  # noqa: E402
    EnvConfig,
    EpisodeSpec,
    ExpertActor,
    MetaworldTasks,
    Rollouts,
)

# Metaworld's experts succeed on 90-100% of episodes; with these fixed seeds every run is the
# same, so the bar below is a property of the experts, not luck.
EXPERT_EPISODES = 5
EXPERT_MIN_SUCCESSES = 4


def test_task_sets_and_names_resolve():
    assert mw.resolve_tasks("mt10") == mw.MT10_TASKS
    assert len(mw.MT10_TASKS) == 10
    assert mw.resolve_tasks("shared-scene") == ("reach-v3", "push-v3", "pick-place-v3")
    assert mw.resolve_tasks("reach, push-v3") == ("reach-v3", "push-v3")
    assert mw.resolve_tasks(["door-open", "window-close-v3"]) == (
        "door-open-v3",
        "window-close-v3",
    )
    with pytest.raises(ValueError, match=r"tasks: unknown Metaworld task 'dor-open'"):
        mw.resolve_tasks("reach,dor-open")
    with pytest.raises(ValueError, match="did you mean door-open-v3"):
        mw.resolve_tasks("door-open-v2")
    with pytest.raises(ValueError, match="more than once"):
        mw.resolve_tasks("reach,reach-v3")
    with pytest.raises(ValueError, match="empty"):
        mw.resolve_tasks(" , ")
    assert mw.default_goal_mode("shared-scene") == "fixed"
    assert mw.default_goal_mode("mt10") == mw.default_goal_mode("reach,push") == "observed"


def test_config_is_checked():
    with pytest.raises(ValueError, match="horizon"):
        EnvConfig(horizon=0)
    with pytest.raises(ValueError, match="horizon"):
        EnvConfig(horizon=501)
    with pytest.raises(ValueError, match="goal"):
        EnvConfig(goal="hidden")
    cfg = EnvConfig(tasks="reach,push")
    assert cfg.tasks == ("reach-v3", "push-v3")
    assert (cfg.state_dim, cfg.obs_dim) == (39, 41)
    assert EnvConfig(tasks="shared-scene", goal="fixed").state_dim == 36


def test_observe_appends_the_task_code():
    states = np.arange(12, dtype=np.float32).reshape(2, 2, 3)
    obs = mw.observe(states, np.array([[0, 2], [1, 1]]), 3)
    assert obs.shape == (2, 2, 6) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[..., :3], states)
    np.testing.assert_array_equal(obs[0, 1, 3:], [0, 0, 1])
    np.testing.assert_array_equal(mw.observe(states[0], 1, 3)[:, 3:], [[0, 1, 0], [0, 1, 0]])
    every = mw.observe(states[:1], np.arange(3)[:, None], 3)  # every state with every task
    assert every.shape == (3, 2, 6)
    np.testing.assert_array_equal(every[2, 1], [*states[0, 1], 0, 0, 1])


@pytest.fixture(scope="module")
def shared() -> MetaworldTasks:
    tasks = MetaworldTasks(EnvConfig(tasks="shared-scene", goal="fixed", horizon=120))
    yield tasks
    tasks.close()


def test_seeds_give_metaworld_variations(shared):
    a, b = shared.reset(0, 7), shared.reset(0, 7)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (mw.RAW_OBS_DIM,)
    c = shared.reset(0, 8)
    assert not np.allclose(a[4:7], c[4:7])  # the puck moved
    env = shared._env(1)
    low, high = env._random_reset_space.low, env._random_reset_space.high
    for seed in range(20):
        shared.reset(1, seed)
        vector = shared.reset_vector(1)
        assert np.all(vector[:3] >= low[:3]) and np.all(vector[:3] <= high[:3])
        assert np.linalg.norm(vector[:2] - vector[3:5]) >= 0.15


def test_observed_goals_are_metaworld_draws_and_every_seed_resets():
    # Seeds whose first draw puts the puck within 15 cm of the goal used to loop forever in
    # Metaworld's reset; Metaworld redraws them itself now.
    tasks = MetaworldTasks(EnvConfig(tasks="reach,push"))
    try:
        goals, pucks = [], []
        for seed in range(40):
            raw = tasks.reset(0, mw.episode_seed(0, "test", seed))
            goals.append(raw[-3:])
            pucks.append(raw[4:7])
            vector = tasks.reset_vector(0)
            np.testing.assert_allclose(raw[-3:], vector[3:], atol=1e-6)
            assert np.linalg.norm(vector[:2] - vector[3:5]) >= 0.15
        env = tasks._env(0)
        goals = np.array(goals)
        assert np.all(goals >= env.goal_space.low - 1e-9) and np.all(
            goals <= env.goal_space.high + 1e-9
        )
        assert (
            np.std(goals, axis=0).min() > 0.02
            and np.std(np.array(pucks)[:, :2], axis=0).min() > 0.02
        )
        np.testing.assert_array_equal(tasks.reset(1, 3), tasks.reset(1, 3))
    finally:
        tasks.close()


def test_fixed_goals_are_the_goal_box_centres_and_hidden_from_the_state(shared):
    for task in range(3):
        env = shared._env(task)
        centre = (env.goal_space.low + env.goal_space.high) / 2
        goals = []
        for seed in (0, 1, 2):
            raw = shared.reset(task, seed)
            goals.append(raw[-3:])
            # push-v3 puts its goal at the puck's resting height; x and y are the centre's.
            np.testing.assert_allclose(raw[-3:-1], centre[:2], atol=1e-6)
            state = shared.state(raw)
            assert state.shape == (36,) and state.dtype == np.float32
            np.testing.assert_allclose(state, raw[:36], rtol=1e-6)
        np.testing.assert_array_equal(goals[0], goals[1])
        np.testing.assert_array_equal(goals[0], goals[2])


def test_fixed_goals_refuse_tasks_whose_goal_follows_their_objects():
    tasks = MetaworldTasks(EnvConfig(tasks="door-open", goal="fixed"))
    with pytest.raises(ValueError, match="door-open-v3 places its goal relative"):
        tasks.reset(0, 0)


def test_episodes_stop_at_success_or_the_horizon(shared):
    expert = ExpertActor(shared.config.tasks)
    episode = shared.run(EpisodeSpec(1, 3), expert)
    assert episode.success and 1 <= episode.length < shared.config.horizon
    assert episode.states.shape == (episode.length, 36)
    assert episode.actions.shape == (episode.length, 4)
    np.testing.assert_allclose(episode.states[0], shared.first_state(1, 3))
    assert np.abs(episode.actions).max() <= 1.0

    class Still:
        def episode(self, task, seed, stochastic):
            return lambda raw, state: np.array([0.0, 0.0, 0.0, 5.0], np.float32)

    idle = shared.run(EpisodeSpec(0, 3), Still())
    assert not idle.success and idle.length == shared.config.horizon
    np.testing.assert_array_equal(idle.actions[:, 3], 1.0)  # clipped to the action box
    with pytest.raises(ValueError, match="task must be in 0..2"):
        shared.run(EpisodeSpec(3, 0), expert)


def test_workers_give_the_same_episodes_as_one_process():
    cfg = EnvConfig(tasks="reach,push", horizon=80)
    specs = [EpisodeSpec(t, s) for s in range(3) for t in range(2)]
    expert = ExpertActor(cfg.tasks)
    with Rollouts(cfg, workers=0) as local, Rollouts(cfg, workers=2) as pool:
        a, b = local.run(specs, expert), pool.run(specs, expert)
        assert pool.run([], expert) == []
    assert [(e.task, e.seed) for e in b] == [(s.task, s.seed) for s in specs]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.states, y.states)
        np.testing.assert_array_equal(x.actions, y.actions)
        assert x.success == y.success
    with pytest.raises(ValueError, match="workers"):
        Rollouts(cfg, workers=-1)


@pytest.mark.parametrize(
    ("tasks", "goal"),
    [("mt10", "observed"), ("shared-scene", "fixed")],
)
def test_the_experts_solve_every_task_of_both_sets(tasks, goal):
    cfg = EnvConfig(tasks=tasks, goal=goal, horizon=200)
    with Rollouts(cfg, workers=2) as rollouts:
        report, episodes = mw.measure_experts(rollouts, EXPERT_EPISODES, seed=0)
    assert report.tasks == list(cfg.tasks)
    for name, rate in zip(report.tasks, report.success, strict=True):
        assert rate * EXPERT_EPISODES >= EXPERT_MIN_SUCCESSES, (
            f"{name}: {rate:.0%}\n{report.format()}"
        )
    assert len(episodes) == EXPERT_EPISODES * cfg.n_tasks
    assert report.sim_ms_per_step > 0 and "expert success" in report.format()


def test_the_classifier_counts_ties_and_separates_distinct_tasks():
    rng = np.random.default_rng(0)
    same = [rng.normal(size=(40, 3)) for _ in range(2)]
    apart = [same[0], same[1] + 100.0]
    # Three equidistant neighbours of the probe, two of its own task: a tie counts 2/3.
    probe = np.zeros((1, 2))
    ring = [
        np.r_[probe, [[1.0, 0.0]], [[-1.0, 0.0]]],
        np.array([[0.0, 1.0], [5.0, 5.0]]),
    ]
    tied = mw.first_state_classifier(ring, ["a", "b"])
    assert tied.per_task[0] == pytest.approx((2 / 3 + 1 + 1) / 3)
    mixed = mw.first_state_classifier(same, ["a", "b"])
    assert abs(mixed.accuracy - 0.5) < 0.2 and mixed.chance == 0.5
    assert mw.first_state_classifier(apart, ["a", "b"]).accuracy == 1.0
    # One coordinate that barely differs: invisible raw, decisive once standardised.
    shifted = [np.c_[s, np.full(40, 1e-4 * c)] for c, s in enumerate(same)]
    report = mw.first_state_classifier(shifted, ["a", "b"])
    assert report.accuracy < 0.7 and report.accuracy_standardized == 1.0


def test_the_shared_scene_hides_the_task_and_mt10_does_not(shared):
    n = 30
    first = [np.stack([shared.first_state(c, 1000 * c + i) for i in range(n)]) for c in range(3)]
    report = mw.first_state_classifier(first, shared.config.tasks)
    assert abs(report.accuracy - 1 / 3) < 0.15, report.format()
    # Reach and pick-place start in identical states; push's puck rests 0.6 mm lower.
    assert report.per_task_standardized[1] == 1.0
    assert max(report.per_task_standardized[0], report.per_task_standardized[2]) < 0.8
    mt10 = MetaworldTasks(EnvConfig(tasks="mt10"))
    try:
        first = [np.stack([mt10.first_state(c, 1000 * c + i) for i in range(8)]) for c in range(10)]
    finally:
        mt10.close()
    report = mw.first_state_classifier(first, mt10.config.tasks)
    # MT10's scenes differ, except reach and pick-place: the same puck, the same goal box.
    others = [
        a
        for name, a in zip(report.tasks, report.per_task, strict=True)
        if name not in ("reach-v3", "pick-place-v3")
    ]
    assert report.accuracy > 0.7 and np.mean(others) > 0.9, report.format()
