"""Metaworld tasks as one multi-task environment, with the scripted experts as demonstrators.

Every task is a Metaworld 3.1.1 ``*-v3`` environment (MuJoCo 3.3.0 on the CPU). An episode of
task ``c`` is drawn from a seed: the seed gives the task's *reset vector* (object and goal
positions, uniform over the task's own reset box, as Metaworld's benchmarks sample their
variations), the episode ends when the task reports success or at the horizon, and actions are
clipped to Metaworld's action box ``[-1, 1]^4`` (what the simulator applies).

What a policy sees (the *state*, ``state_dim`` values) depends on the goal mode:

``goal="observed"`` (the default, the standard MT observation)
    Metaworld's 39 values: hand position, gripper opening, object positions and orientations
    (padded to 14), the same 18 values of the previous step, and the goal position. Goals are
    random per episode.
``goal="fixed"``
    The first 36 values (no goal), and each task's goal held at the centre of its goal box, so
    the goal is a property of the task (known from the task input). Only for tasks whose reset
    vector ends with their goal (reach, push, pick-place and their kin); others raise.

The task input is a one-hot code of the task (:func:`observe`); the scripted
expert of a task (``metaworld.policies``) acts on the full 39-value observation, so it always
knows the goal.

Two task sets are built in (:data:`TASK_SETS`), and any list of Metaworld names works:

``mt10``
    The ten tasks of Metaworld's MT10 benchmark (goals observed): tasks of unequal difficulty
    whose scenes differ, so the first observation alone tells the task, except reach from
    pick-place (the same puck and goal box).
``shared-scene``
    ``reach-v3``, ``push-v3``, ``pick-place-v3`` with fixed goals: one puck on one table, the
    same reset box for the puck, the same hand start. The first state does not tell the task:
    :func:`first_state_classifier` measures it (reach and pick-place start in identical states;
    the puck of push-v3 rests 0.6 mm lower, which only a classifier that rescales that one
    coordinate notices).

Episodes run in worker processes (:class:`Rollouts`, ``workers=2`` on a 2-core machine), each
worker with one Metaworld environment per task, created on first use, stepping episodes of
different tasks side by side. A rollout is a list of :class:`EpisodeSpec` (task, seed,
stochastic) and an *actor*: any picklable object with ``episode(task, seed, stochastic) ->
step`` where ``step(raw_obs, state) -> action`` (:class:`ExpertActor` wraps the scripted
experts; the demo's torch policy is another), optionally with a batched deterministic
``mode_batch``. Episodes do not depend on how many workers run them, up to the rounding of a
batched forward (the rows batched together depend on the share of episodes a worker gets).

Run ``python -m amf_selector.demo.metaworld_env --tasks mt10`` to measure the experts' success
per task, the step costs and the first-state classifier of a task set.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import pickle
import re
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

__all__ = [
    "ACTION_DIM",
    "GOAL_MODES",
    "MT10_TASKS",
    "RAW_OBS_DIM",
    "SHARED_SCENE_TASKS",
    "TASK_SETS",
    "Actor",
    "ClassifierReport",
    "EnvConfig",
    "Episode",
    "EpisodeSpec",
    "ExpertActor",
    "ExpertReport",
    "MetaworldTasks",
    "Rollouts",
    "StepFn",
    "default_goal_mode",
    "first_state_classifier",
    "episode_seed",
    "measure_experts",
    "observe",
    "resolve_tasks",
]

#: The ten tasks of Metaworld's MT10 benchmark, in its order.
MT10_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
#: Tasks of one scene with one initial-state distribution (goals fixed per task).
SHARED_SCENE_TASKS: tuple[str, ...] = ("reach-v3", "push-v3", "pick-place-v3")
#: Built-in task sets by name.
TASK_SETS: dict[str, tuple[str, ...]] = {"mt10": MT10_TASKS, "shared-scene": SHARED_SCENE_TASKS}
#: How goals enter the state (see the module docstring).
GOAL_MODES: tuple[str, ...] = ("observed", "fixed")
#: Metaworld's action: hand displacement (3) and gripper effort (1), each in [-1, 1].
ACTION_DIM = 4
#: Metaworld's observation size (with the goal).
RAW_OBS_DIM = 39
#: Metaworld stops an episode at 500 steps.
MAX_HORIZON = 500
_GOAL = 3
# Metaworld's reach/push/pick-place resets redraw an object closer than this to its goal.
_MIN_OBJECT_GOAL_DISTANCE = 0.15
# metaworld.policies warns on every step whose gain saturates the action box; the action is
# clipped anyway, so the warning says nothing here.
_EXPERT_WARNING = "Constant(s) may be too high"


def _known_tasks() -> tuple[str, ...]:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return tuple(ALL_V3_ENVIRONMENTS)


def resolve_tasks(spec: str | Sequence[str]) -> tuple[str, ...]:
    """Turn a task-set name or a list of Metaworld task names into ``*-v3`` names.

    Parameters
    ----------
    spec : str or sequence of str
        A name of :data:`TASK_SETS` (``"mt10"``, ``"shared-scene"``), a comma-separated list,
        or a sequence of names, each with or without the ``-v3`` suffix (``"reach,push-v3"``).

    Returns
    -------
    tuple of str
        The task names, in the given order.

    Raises
    ------
    ValueError
        If a name is unknown (the message lists the close matches), repeated, or the list is
        empty.
    """
    if isinstance(spec, str):
        if spec in TASK_SETS:
            return TASK_SETS[spec]
        parts = [p.strip() for p in spec.split(",") if p.strip()]
    else:
        parts = [str(p).strip() for p in spec]
    if not parts:
        raise ValueError("tasks: the list of task names is empty")
    known = _known_tasks()
    names = []
    for part in parts:
        name = part if part.endswith("-v3") else f"{part}-v3"
        if name not in known:
            base = re.sub(r"-v\d+$", "", part)
            close = [k for k in known if base and base in k][:6]
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ValueError(
                f"tasks: unknown Metaworld task {part!r} (task sets: {', '.join(TASK_SETS)}; "
                f"tasks: the {len(known)} names of metaworld.env_dict.ALL_V3_ENVIRONMENTS){hint}"
            )
        names.append(name)
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"tasks: {', '.join(repeated)} given more than once")
    return tuple(names)


def default_goal_mode(spec: str | Sequence[str]) -> str:
    """Return the goal mode of a task spec: ``fixed`` for ``shared-scene``, else ``observed``."""
    return "fixed" if spec == "shared-scene" else "observed"


@dataclass(frozen=True)
class EnvConfig:
    """The multi-task environment.

    Attributes
    ----------
    tasks : tuple of str
        Metaworld task names (anything :func:`resolve_tasks` takes; stored resolved).
    horizon : int
        Steps after which an unsuccessful episode stops (1..500).
    goal : {"observed", "fixed"}
        How goals enter the state (module docstring).
    """

    tasks: tuple[str, ...] = MT10_TASKS
    horizon: int = 150
    goal: str = "observed"

    def __post_init__(self) -> None:
        """Resolve the task names and check the ranges."""
        object.__setattr__(self, "tasks", resolve_tasks(self.tasks))
        if not 1 <= self.horizon <= MAX_HORIZON:
            raise ValueError(f"horizon must be in 1..{MAX_HORIZON} (Metaworld's limit)")
        if self.goal not in GOAL_MODES:
            raise ValueError(f"goal must be one of {GOAL_MODES}; got {self.goal!r}")

    @property
    def n_tasks(self) -> int:
        """Number of tasks T."""
        return len(self.tasks)

    @property
    def state_dim(self) -> int:
        """Size of the state a policy sees (without the task input)."""
        return RAW_OBS_DIM if self.goal == "observed" else RAW_OBS_DIM - _GOAL

    @property
    def obs_dim(self) -> int:
        """Size of the policy input: the state and the one-hot task code."""
        return self.state_dim + self.n_tasks


class EpisodeSpec(NamedTuple):
    """One episode to run: its task (an index into ``EnvConfig.tasks``), seed and mode."""

    task: int
    seed: int
    stochastic: bool = False


@dataclass
class Episode:
    """One finished episode.

    Attributes
    ----------
    task, seed : int
        What it was run from (:class:`EpisodeSpec`).
    states : numpy.ndarray, shape (L, state_dim), float32
        The state before each action.
    actions : numpy.ndarray, shape (L, 4), float32
        The actions applied (clipped to [-1, 1]).
    success : bool
        Whether the task reported success (the episode stops at the first success).
    sim_seconds, act_seconds : float
        Wall time spent in Metaworld's ``step`` and in the actor.
    cpu_seconds : float
        CPU time of the whole episode (reset included) in its process: unlike wall time, it
        barely depends on what else the machine runs.
    """

    task: int
    seed: int
    states: np.ndarray
    actions: np.ndarray
    success: bool
    sim_seconds: float = 0.0
    act_seconds: float = 0.0
    cpu_seconds: float = 0.0

    @property
    def length(self) -> int:
        """Number of steps L."""
        return int(self.actions.shape[0])


StepFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class Actor(Protocol):
    """What a rollout runs: one step function per episode.

    An actor may also have ``mode_batch(states f32[n, state_dim], tasks int[n]) -> f32[n, 4]``,
    the deterministic actions of a batch of states; the deterministic episodes of different
    tasks then share one call per step (:meth:`MetaworldTasks.run_many`).
    """

    def episode(self, task: int, seed: int, stochastic: bool) -> StepFn:
        """Return ``step(raw_obs f64[39], state f32[state_dim]) -> action f32[4]``."""
        ...


class ExpertActor:
    """Metaworld's scripted expert of each task (deterministic; ``stochastic`` is ignored).

    Parameters
    ----------
    tasks : sequence of str
        The task names, in the environment's order.
    """

    def __init__(self, tasks: Sequence[str]) -> None:
        self.tasks = tuple(tasks)
        self._policies: dict[int, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the task names only (the expert objects are rebuilt in each process)."""
        return {"tasks": self.tasks, "_policies": {}}

    def episode(self, task: int, seed: int, stochastic: bool) -> StepFn:
        """Return the expert's step function for ``task``."""
        if task not in self._policies:
            from metaworld.policies import ENV_POLICY_MAP

            # Once per process, and only this message of Metaworld's policies (a per-step
            # catch_warnings would cost more than the expert itself).
            warnings.filterwarnings(
                "ignore", message=re.escape(_EXPERT_WARNING), category=UserWarning
            )

            self._policies[task] = ENV_POLICY_MAP[self.tasks[task]]()
        policy = self._policies[task]

        def step(raw_obs: np.ndarray, state: np.ndarray) -> np.ndarray:
            return np.asarray(policy.get_action(raw_obs), np.float32)

        return step


class MetaworldTasks:
    """One Metaworld environment per task, in this process, created on first use.

    Parameters
    ----------
    config : EnvConfig
        The environment.
    """

    def __init__(self, config: EnvConfig) -> None:
        self.config = config
        self._envs: dict[int, Any] = {}

    @property
    def n_tasks(self) -> int:
        """Number of tasks T."""
        return self.config.n_tasks

    def _env(self, task: int) -> Any:
        if not 0 <= task < self.n_tasks:
            raise ValueError(f"task must be in 0..{self.n_tasks - 1}; got {task}")
        env = self._envs.get(task)
        if env is None:
            from metaworld.env_dict import ALL_V3_ENVIRONMENTS

            name = self.config.tasks[task]
            env = ALL_V3_ENVIRONMENTS[name]()
            if self.config.goal == "fixed":
                _check_goal_is_last(name, env)
            space = env._random_reset_space
            # A task with the goal observed (Metaworld's MT setting); its vector is replaced
            # before every reset.
            self._set_vector(task, env, (space.low + space.high) / 2.0)
            self._envs[task] = env
        return env

    def _set_vector(self, task: int, env: Any, vector: np.ndarray) -> None:
        from metaworld.types import Task

        data = {"env_cls": type(env), "rand_vec": vector, "partially_observable": False}
        # The public way to pin a variation: a Task whose data Metaworld unpickles itself.
        env.set_task(Task(env_name=self.config.tasks[task], data=pickle.dumps(data)))

    def reset(self, task: int, seed: int) -> np.ndarray:
        """Start an episode of ``task`` from ``seed``; return Metaworld's 39-value observation.

        With ``goal="observed"`` Metaworld draws the variation itself from a generator seeded
        with ``seed`` (its reset box, and its own rule that redraws objects too close to their
        goal: a reset with a pinned vector that breaks the rule would loop forever). With
        ``goal="fixed"`` the objects are drawn uniformly from ``seed``, redrawn by the same rule
        (15 cm from the goal), and the goal is the centre of the task's goal box.
        """
        env = self._env(task)
        if self.config.goal == "observed":
            # Metaworld has no public switch from pinned to seeded variations; these two
            # attributes are the ones its own benchmark construction sets.
            env._freeze_rand_vec = False
            env.seeded_rand_vec = True
            env.seed(int(seed))
        else:
            self._set_vector(task, env, self._fixed_goal_vector(env, seed))
        obs, _ = env.reset()
        return np.asarray(obs, np.float64)

    def reset_vector(self, task: int) -> np.ndarray:
        """Return the reset vector (object, goal positions) of the last episode of ``task``."""
        return np.array(self._env(task)._last_rand_vec, np.float64)

    @staticmethod
    def _fixed_goal_vector(env: Any, seed: int) -> np.ndarray:
        # The box Metaworld's benchmarks sample variations from (no public accessor).
        space = env._random_reset_space
        goal = (env.goal_space.low + env.goal_space.high) / 2.0
        rng = np.random.default_rng(seed)
        for _ in range(1000):
            vector = rng.uniform(space.low, space.high)
            vector[-_GOAL:] = goal
            if np.linalg.norm(vector[:2] - goal[:2]) >= _MIN_OBJECT_GOAL_DISTANCE:
                return vector
        raise ValueError(f"no object position 15 cm from the fixed goal {goal} in {space}")

    def state(self, raw_obs: np.ndarray) -> np.ndarray:
        """Return the state a policy sees of one observation (or a batch), float32."""
        return np.asarray(raw_obs[..., : self.config.state_dim], np.float32)

    def run(self, spec: EpisodeSpec, actor: Actor) -> Episode:
        """Run one episode of ``actor``: until success or the horizon."""
        return self.run_many([spec], actor)[0]

    def run_many(self, specs: Sequence[EpisodeSpec], actor: Actor) -> list[Episode]:
        """Run episodes, those of different tasks side by side; results in the order of ``specs``.

        Each environment runs one episode at a time, so ``specs`` go in *waves* of at most one
        episode per task, stepped in lockstep. When the actor has ``mode_batch(states, tasks)``
        its deterministic episodes of a wave share one batched call per step (a policy's
        forward costs about as much as a Metaworld step, and ten rows cost little more than
        one); other episodes call their own step function.
        """
        waves: list[list[int]] = []
        for i, spec in enumerate(specs):
            wave = next((w for w in waves if all(specs[j].task != spec.task for j in w)), None)
            if wave is None:
                waves.append([i])
            else:
                wave.append(i)
        out: list[Episode | None] = [None] * len(specs)
        for wave in waves:
            for i, episode in zip(
                wave, self._run_wave([specs[i] for i in wave], actor), strict=True
            ):
                out[i] = episode
        return [e for e in out if e is not None]

    def _run_wave(self, specs: list[EpisodeSpec], actor: Actor) -> list[Episode]:
        """Run episodes of distinct tasks in lockstep."""
        cpu = time.process_time()
        n, horizon = len(specs), self.config.horizon
        envs = [self._env(s.task) for s in specs]
        raws = [self.reset(s.task, s.seed) for s in specs]
        batched = hasattr(actor, "mode_batch")
        steps = [
            None if batched and not s.stochastic else actor.episode(s.task, s.seed, s.stochastic)
            for s in specs
        ]
        tasks = np.array([s.task for s in specs])
        states = np.empty((n, horizon, self.config.state_dim), np.float32)
        actions = np.empty((n, horizon, ACTION_DIM), np.float32)
        lengths = np.zeros(n, np.int64)
        success = np.zeros(n, bool)
        sim, act = np.zeros(n), np.zeros(n)
        active = list(range(n))
        for t in range(horizon):
            if not active:
                break
            for i in active:
                states[i, t] = self.state(raws[i])
            t0 = time.perf_counter()
            rows = [i for i in active if steps[i] is None]
            if rows:
                actions[rows, t] = actor.mode_batch(states[rows, t], tasks[rows])  # type: ignore[attr-defined]
            for i in active:
                if steps[i] is not None:
                    actions[i, t] = steps[i](raws[i], states[i, t])  # type: ignore[misc]
            actions[active, t] = np.clip(actions[active, t], -1.0, 1.0)  # (a fancy index copies)
            share = (time.perf_counter() - t0) / len(active)
            still = []
            for i in active:
                t1 = time.perf_counter()
                raws[i], _, _, _, info = envs[i].step(actions[i, t])
                sim[i] += time.perf_counter() - t1
                act[i] += share
                lengths[i] = t + 1
                if info["success"]:
                    success[i] = True
                else:
                    still.append(i)
            active = still
        cpu_share = (time.process_time() - cpu) / max(int(lengths.sum()), 1)
        return [
            Episode(
                s.task,
                s.seed,
                states[i, : lengths[i]].copy(),
                actions[i, : lengths[i]].copy(),
                bool(success[i]),
                float(sim[i]),
                float(act[i]),
                cpu_share * int(lengths[i]),
            )
            for i, s in enumerate(specs)
        ]

    def first_state(self, task: int, seed: int) -> np.ndarray:
        """Return the state an episode of ``task`` from ``seed`` starts in (a reset, no step)."""
        return self.state(self.reset(task, seed))

    def close(self) -> None:
        """Close the environments."""
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def observe(states: np.ndarray, tasks: np.ndarray | int, n_tasks: int) -> np.ndarray:
    """Return policy inputs: ``states`` (..., state_dim) and the one-hot code of ``tasks``.

    ``tasks`` is one task id or an array that broadcasts with ``states.shape[:-1]`` (a state
    batch (1, S, d) with tasks (T, 1) gives every state with every task, (T, S, d + T)); float32.
    """
    states = np.asarray(states, np.float32)
    tasks = np.asarray(tasks)
    lead = np.broadcast_shapes(states.shape[:-1], tasks.shape)
    codes = np.eye(n_tasks, dtype=np.float32)[np.broadcast_to(tasks, lead)]
    states = np.broadcast_to(states, (*lead, states.shape[-1]))
    return np.concatenate([states, codes], axis=-1)


def _check_goal_is_last(name: str, env: Any) -> None:
    space, goal = env._random_reset_space, env.goal_space
    n = goal.low.shape[0]
    ends_with_goal = (
        space.low.shape[0] > n
        and np.array_equal(space.low[-n:], goal.low)
        and np.array_equal(space.high[-n:], goal.high)
    )
    if n != _GOAL or not ends_with_goal:
        raise ValueError(
            f"goal='fixed' needs tasks whose reset vector ends with their goal position "
            f"(reach, push, pick-place, ...); {name} places its goal relative to its objects: "
            "use goal='observed'"
        )


# ----------------------------------------------------------------------------------------------
# Worker processes

_WORKER: dict[str, MetaworldTasks] = {}


def _worker_init(config: EnvConfig) -> None:
    import os

    # One core per worker: the physics is single-threaded, and so should a policy's forward be.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    _WORKER["tasks"] = MetaworldTasks(config)


def _worker_run(actor: Actor, specs: list[EpisodeSpec]) -> list[Episode]:
    return _WORKER["tasks"].run_many(specs, actor)


def _worker_first_states(specs: list[EpisodeSpec]) -> list[np.ndarray]:
    tasks = _WORKER["tasks"]
    return [tasks.first_state(spec.task, spec.seed) for spec in specs]


class Rollouts:
    """Runs episodes, in ``workers`` processes (0: in this process).

    Parameters
    ----------
    config : EnvConfig
        The environment.
    workers : int, optional
        Worker processes (each holds one Metaworld environment per task). 0 runs everything in
        this process.

    Examples
    --------
    >>> with Rollouts(EnvConfig(tasks=("reach", "push")), workers=2) as rollouts:  # doctest: +SKIP
    ...     episodes = rollouts.run([EpisodeSpec(0, seed) for seed in range(8)],
    ...                             ExpertActor(rollouts.config.tasks))
    """

    def __init__(self, config: EnvConfig, workers: int = 0) -> None:
        if workers < 0:
            raise ValueError(f"workers must be >= 0; got {workers}")
        self.config = config
        self.workers = workers
        self._local = MetaworldTasks(config) if workers == 0 else None
        self._pool: ProcessPoolExecutor | None = None
        if workers:
            self._pool = ProcessPoolExecutor(
                max_workers=workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init,
                initargs=(config,),
            )

    def __enter__(self) -> Rollouts:
        """Return self."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop the workers."""
        self.close()

    def run(self, specs: Sequence[EpisodeSpec], actor: Actor) -> list[Episode]:
        """Run every episode of ``specs`` with ``actor``; results in the order of ``specs``."""
        specs = self._checked(specs)
        if self._local is not None:
            return self._local.run_many(specs, actor)
        return self._spread(_worker_run, specs, actor)

    def first_states(self, specs: Sequence[EpisodeSpec]) -> list[np.ndarray]:
        """Return the state each episode of ``specs`` starts in (resets only), in order."""
        specs = self._checked(specs)
        if self._local is not None:
            return [self._local.first_state(s.task, s.seed) for s in specs]
        return self._spread(_worker_first_states, specs)

    def _checked(self, specs: Sequence[EpisodeSpec]) -> list[EpisodeSpec]:
        out = [EpisodeSpec(int(s[0]), int(s[1]), bool(s[2])) for s in specs]
        for s in out:
            if not 0 <= s.task < self.config.n_tasks:
                raise ValueError(f"task must be in 0..{self.config.n_tasks - 1}; got {s.task}")
        return out

    def _spread(self, fn: Callable[..., list[Any]], specs: list[EpisodeSpec], *args: Any):
        """Run ``fn(*args, share)`` on interleaved shares in the workers; results in order."""
        assert self._pool is not None
        n = min(self.workers, len(specs))
        if n == 0:
            return []
        # Interleaved shares balance the tasks (and so the costs) across workers.
        shares = [specs[i::n] for i in range(n)]
        columns = [[a] * n for a in args]
        parts = list(self._pool.map(fn, *columns, shares))
        out: list[Any] = [None] * len(specs)
        for i, part in enumerate(parts):
            for j, item in enumerate(part):
                out[i + j * n] = item
        return out

    def close(self) -> None:
        """Stop the worker processes and close the environments."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._local is not None:
            self._local.close()


# ----------------------------------------------------------------------------------------------
# Measurements: expert success, step costs, first-state classifier


@dataclass
class ExpertReport:
    """Expert success and step costs per task.

    Attributes
    ----------
    tasks : list of str
        Task names.
    success : list of float
        Success rate of each task's expert within the horizon.
    steps : list of float
        Mean episode length of each task (successful episodes stop early).
    episodes : int
        Episodes per task.
    sim_ms_per_step, act_ms_per_step : float
        Mean wall milliseconds per step in Metaworld's ``step`` and in the expert.
    cpu_ms_per_step : float
        Mean CPU milliseconds per step of a whole episode (resets included).
    wall_seconds : float
        Wall time of the rollouts.
    workers : int
        Worker processes used.
    """

    tasks: list[str]
    success: list[float]
    steps: list[float]
    episodes: int
    sim_ms_per_step: float
    act_ms_per_step: float
    cpu_ms_per_step: float
    wall_seconds: float
    workers: int

    def format(self) -> str:
        """Format a table of the experts' success per task."""
        lines = [f"{'task':<26} {'expert success':>14} {'mean steps':>10}"]
        for name, ok, steps in zip(self.tasks, self.success, self.steps, strict=True):
            lines.append(f"{name:<26} {ok:>14.0%} {steps:>10.1f}")
        total = sum(self.steps) * self.episodes
        lines.append(
            f"{self.episodes} episodes per task; {self.sim_ms_per_step:.2f} ms per Metaworld "
            f"step + {self.act_ms_per_step:.3f} ms per expert action (wall), "
            f"{self.cpu_ms_per_step:.2f} CPU ms per step; {total:.0f} steps in "
            f"{self.wall_seconds:.1f} s on {max(self.workers, 1)} process(es)"
        )
        return "\n".join(lines)


def measure_experts(
    rollouts: Rollouts, episodes: int, seed: int = 0
) -> tuple[ExpertReport, list[Episode]]:
    """Run ``episodes`` expert episodes of every task; return the report and the episodes."""
    cfg = rollouts.config
    specs = [
        EpisodeSpec(c, episode_seed(seed, "expert-check", c, i))
        for c in range(cfg.n_tasks)
        for i in range(episodes)
    ]
    start = time.perf_counter()
    result = rollouts.run(specs, ExpertActor(cfg.tasks))
    wall = time.perf_counter() - start
    steps = sum(e.length for e in result)
    by_task = [[e for e in result if e.task == c] for c in range(cfg.n_tasks)]
    report = ExpertReport(
        tasks=list(cfg.tasks),
        success=[float(np.mean([e.success for e in es])) for es in by_task],
        steps=[float(np.mean([e.length for e in es])) for es in by_task],
        episodes=episodes,
        sim_ms_per_step=1e3 * sum(e.sim_seconds for e in result) / max(steps, 1),
        act_ms_per_step=1e3 * sum(e.act_seconds for e in result) / max(steps, 1),
        cpu_ms_per_step=1e3 * sum(e.cpu_seconds for e in result) / max(steps, 1),
        wall_seconds=wall,
        workers=rollouts.workers,
    )
    return report, result


@dataclass
class ClassifierReport:
    """How well the task can be told from an episode's first state.

    Leave-one-out 1-nearest-neighbour accuracy over first states drawn independently per task,
    on the raw state (the values a policy sees) and on the state with every coordinate scaled to
    unit variance (which lets a coordinate that barely varies, such as a puck's resting height,
    decide).

    Attributes
    ----------
    tasks : list of str
        Task names.
    accuracy : float
        Raw-state accuracy.
    accuracy_standardized : float
        Standardised-state accuracy.
    per_task : list of float
        Raw-state accuracy per task.
    per_task_standardized : list of float
        Standardised-state accuracy per task.
    chance : float
        ``1 / T``.
    samples_per_task : int
        First states per task.
    """

    tasks: list[str]
    accuracy: float
    accuracy_standardized: float
    per_task: list[float]
    per_task_standardized: list[float]
    chance: float
    samples_per_task: int

    def format(self) -> str:
        """Format the report as one paragraph."""
        per = ", ".join(
            f"{n} {a:.2f}/{b:.2f}"
            for n, a, b in zip(self.tasks, self.per_task, self.per_task_standardized, strict=True)
        )
        return (
            f"task from the first state (leave-one-out 1-NN, {self.samples_per_task} per task): "
            f"accuracy {self.accuracy:.3f} raw, {self.accuracy_standardized:.3f} standardised, "
            f"chance {self.chance:.3f} (per task raw/standardised: {per})"
        )


def first_state_classifier(
    first_states: Sequence[np.ndarray], tasks: Sequence[str]
) -> ClassifierReport:
    """Leave-one-out 1-NN accuracy of the task from first states.

    Parameters
    ----------
    first_states : sequence of numpy.ndarray, each shape (n, state_dim)
        First states of independent episodes of each task.
    tasks : sequence of str
        The task names (for the report).

    Returns
    -------
    ClassifierReport
        A tie between equally near neighbours counts as the fraction of them of the right task.
    """
    x = np.concatenate([np.asarray(s, np.float64) for s in first_states])
    y = np.concatenate([np.full(len(s), c) for c, s in enumerate(first_states)])
    sd = x.std(axis=0)
    varying = sd > 0
    z = (x[:, varying] - x[:, varying].mean(axis=0)) / sd[varying]
    raw_hits, std_hits = _loo_nearest(x, y), _loo_nearest(z, y)
    t = len(first_states)
    return ClassifierReport(
        tasks=list(tasks),
        accuracy=float(raw_hits.mean()),
        accuracy_standardized=float(std_hits.mean()),
        per_task=[float(raw_hits[y == c].mean()) for c in range(t)],
        per_task_standardized=[float(std_hits[y == c].mean()) for c in range(t)],
        chance=1.0 / t,
        samples_per_task=int(min(len(s) for s in first_states)),
    )


def _loo_nearest(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per sample: the share of its nearest other samples (ties kept) with its own label."""
    sq = np.sum(x * x, axis=1)
    d = np.maximum(sq[:, None] + sq[None, :] - 2.0 * x @ x.T, 0.0)
    np.fill_diagonal(d, np.inf)
    nearest = d <= d.min(axis=1, keepdims=True) * (1 + 1e-9) + 1e-18
    return (nearest & (y[None, :] == y[:, None])).sum(axis=1) / nearest.sum(axis=1)


def episode_seed(seed: int, purpose: str, *indices: int) -> int:
    """Return a 63-bit episode seed from an experiment seed, a purpose and indices (stable)."""
    words = [seed, *(ord(ch) for ch in purpose), *indices]
    return int(np.random.SeedSequence(words).generate_state(2, np.uint64)[0] >> np.uint64(1))


# ----------------------------------------------------------------------------------------------
# Command line


@dataclass
class CheckResult:
    """What ``python -m amf_selector.demo.metaworld_env`` measures."""

    config: dict[str, Any]
    experts: ExpertReport
    classifier: ClassifierReport
    load_average: list[float] = field(default_factory=list)


def check(config: EnvConfig, episodes: int, workers: int, seed: int = 0) -> CheckResult:
    """Measure the experts and the first-state classifier of ``config``'s tasks."""
    with Rollouts(config, workers) as rollouts:
        experts, result = measure_experts(rollouts, episodes, seed)
    first = [np.stack([e.states[0] for e in result if e.task == c]) for c in range(config.n_tasks)]
    classifier = first_state_classifier(first, config.tasks)
    load = list(_load_average())
    return CheckResult(asdict(config), experts, classifier, load)


def _load_average() -> Iterator[float]:
    try:
        yield from (float(v) for v in Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m amf_selector.demo.metaworld_env",
        description="Measure Metaworld's scripted experts (success per task, step costs) and how "
        "well the task can be told from the first state, for a task set or list.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--tasks",
        default="mt10",
        help=f"a task set ({', '.join(TASK_SETS)}) or comma-separated Metaworld task names",
    )
    p.add_argument("--goal", choices=GOAL_MODES, help="goal mode (default: per task set)")
    p.add_argument("--horizon", type=int, default=EnvConfig.horizon, help="steps per episode")
    p.add_argument("--episodes", type=int, default=20, help="expert episodes per task")
    p.add_argument("--workers", type=int, default=2, help="worker processes (0: this one)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes")
    p.add_argument("--json", type=Path, help="also write the measurements here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        goal = args.goal or default_goal_mode(args.tasks)
        config = EnvConfig(tasks=resolve_tasks(args.tasks), horizon=args.horizon, goal=goal)
    except ValueError as err:
        parser.error(str(err))
    if args.episodes < 2:
        parser.error("--episodes must be >= 2 (the classifier leaves one out)")
    result = check(config, args.episodes, args.workers, args.seed)
    print(result.experts.format())
    print(result.classifier.format())
    if args.json:
        record = asdict(result)
        args.json.write_text(json.dumps(record, indent=1, default=_json_default) + "\n")
        print(f"wrote {args.json}")
    return 0


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    raise TypeError(f"not JSON serialisable: {type(value)}")


if __name__ == "__main__":
    sys.exit(main())
