"""Active fine-tuning of a GP policy on a 2D double integrator: AMF against the baselines.

The didactic experiment of "Active Fine-Tuning of Multi-Task Policies" (ICML 2025), run against
the real selector over shared memory.

* **Environment** (:class:`PointMass`): a point mass in the plane, state ``(x, y, vx, vy)``,
  action = acceleration (clipped per axis), exact zero-order-hold dynamics with ``dt = 0.1`` for
  40 steps, starting near the origin. Task ``c`` = reach goal ``g_c`` on the unit circle at angle
  ``2 pi c / T`` (``T = 12``); task features ``(cos, sin)``; reward ``-|p - g_c|``; success =
  final distance below 0.1. Vectorised over episodes.
* **Expert** (:class:`PDExpert`): a critically damped PD controller toward the goal plus
  Gaussian action noise (std 0.1); it succeeds ~100% of the time.
* **Policy** (:class:`GPPolicy`): behavioral cloning by exact GP regression, one GP per action
  dimension sharing the product RBF kernel of the selector (docs/design.md#gp-request)
  ``k((s,c),(s',c')) = sigma_p^2 exp(-|s-s'|^2 / 2 l_s^2) exp(-|f_c-f_c'|^2 / 2 l_c^2)``, on
  every 4th state of each demonstration. As a stochastic policy it is Gaussian,
  ``pi(a|s,c) = N(mean(s,c), var(s,c) + rho^2)``; that likelihood gives the importance weights.
* **Loop** (:func:`run_one`): pre-train on ``pretrain_demos`` demonstrations of each of the
  first ``coverage`` goals, then every round ask the selector which task(s) to demonstrate
  (``Client.rank_gp``), get the expert's demonstrations, refit, evaluate the multi-task success
  rate (fixed, seeded evaluation episodes per task).

Strategies: ``amf`` (sum of per-state information gains), ``vtl`` (variance reduction),
``uniform`` and the privileged ``rebalance`` (fewest demonstrations first, knowing the
pre-training counts), all computed by the selector.

Run ``python -m amf_selector.demo.integrator --out DIR`` (``--help`` for the options); it starts
its own selector unless ``--instance`` names a running one, writes ``DIR/results.json`` and
``DIR/success.png`` and prints the area under the success curve per strategy.

What it showed here (December 2026, 10 seeds, 20 rounds, AUC = mean success after each
round): with 1 of 12 goals pre-trained AMF 0.81, uniform 0.62, rebalance 0.77; with 3, 0.88 /
0.68 / 0.85; with 9, 0.99 / 0.91 / 0.99; with 12 all 1.00. VTL tracks AMF within 0.01. The
AMF - uniform gap shrinks with coverage (+0.19 at k = 1, +0.08 at k = 9, 0 at k = 12); AMF is
ahead of privileged rebalancing by about +0.03 at low coverage and ties it from k = 9 on.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..process import default_selector_binary, exit_on_sigterm, selector_process

__all__ = [
    "STRATEGIES",
    "EnvConfig",
    "ExperimentConfig",
    "GPPolicy",
    "PDExpert",
    "PointMass",
    "RunResult",
    "Trajectories",
    "main",
    "run_experiment",
    "run_one",
    "summarize",
]

STRATEGIES = ("amf", "uniform", "rebalance", "vtl")
DEFAULT_COVERAGE = (3, 6, 9)
DEFAULT_SEEDS = 5
FULL_SEEDS = 10
REPO = Path(__file__).resolve().parents[3]


# ----------------------------------------------------------------------------------------------
# Environment and expert


@dataclass(frozen=True)
class EnvConfig:
    """The point-mass environment, its tasks and its expert.

    Attributes
    ----------
    n_tasks : int
        Number of goals T, evenly spaced on the circle.
    goal_radius : float
        Radius of the circle of goals.
    dt : float
        Time step in seconds.
    horizon : int
        Steps per episode.
    success_threshold : float
        An episode succeeds when the final distance to the goal is below this.
    init_pos_std, init_vel_std : float
        Standard deviations of the initial position and velocity around zero.
    action_limit : float
        Actions (accelerations) are clipped to ``[-action_limit, action_limit]`` per axis.
    expert_kp, expert_kd : float
        PD gains of the expert (``kp = w^2``, ``kd = 2 w``: critically damped at ``w = 2``).
    expert_noise : float
        Standard deviation of the Gaussian noise on the expert's actions (the labels keep it).
    """

    n_tasks: int = 12
    goal_radius: float = 1.0
    dt: float = 0.1
    horizon: int = 40
    success_threshold: float = 0.1
    init_pos_std: float = 0.05
    init_vel_std: float = 0.05
    action_limit: float = 8.0
    expert_kp: float = 4.0
    expert_kd: float = 4.0
    expert_noise: float = 0.1


@dataclass(frozen=True)
class Trajectories:
    """A batch of episodes.

    Attributes
    ----------
    states : numpy.ndarray, shape (n, H, 4)
        State at which each action was taken.
    actions : numpy.ndarray, shape (n, H, 2)
        Executed (clipped) actions.
    final : numpy.ndarray, shape (n, 4)
        State after the last action.
    tasks : numpy.ndarray of int64, shape (n,)
        Task of each episode.
    """

    states: np.ndarray
    actions: np.ndarray
    final: np.ndarray
    tasks: np.ndarray

    def __len__(self) -> int:
        """Return the number of episodes."""
        return int(self.tasks.shape[0])

    def subsample(self, stride: int) -> tuple[np.ndarray, np.ndarray]:
        """Return every ``stride``-th state and action, shapes (n, L, 4) and (n, L, 2)."""
        return self.states[:, ::stride], self.actions[:, ::stride]

    @staticmethod
    def concatenate(parts: Sequence[Trajectories]) -> Trajectories:
        """Stack batches of episodes of the same horizon."""
        return Trajectories(
            states=np.concatenate([p.states for p in parts]),
            actions=np.concatenate([p.actions for p in parts]),
            final=np.concatenate([p.final for p in parts]),
            tasks=np.concatenate([p.tasks for p in parts]),
        )


Controller = Callable[[np.ndarray, np.ndarray], np.ndarray]


class PointMass:
    """A 2D double integrator with goals on a circle, vectorised over episodes.

    Parameters
    ----------
    config : EnvConfig, optional
        Environment parameters.
    """

    def __init__(self, config: EnvConfig | None = None) -> None:
        self.config = config or EnvConfig()
        cfg = self.config
        angles = 2.0 * np.pi * np.arange(cfg.n_tasks) / cfg.n_tasks
        self.task_features = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        self.goals = cfg.goal_radius * self.task_features
        dt = cfg.dt
        # x_{t+1} = A x_t + B a_t, exact for constant acceleration over a step.
        self.A = np.array(
            [[1.0, 0.0, dt, 0.0], [0.0, 1.0, 0.0, dt], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
        )
        self.B = np.array([[0.5 * dt * dt, 0.0], [0.0, 0.5 * dt * dt], [dt, 0.0], [0.0, dt]])

    @property
    def n_tasks(self) -> int:
        """Return the number of tasks T."""
        return self.config.n_tasks

    def initial_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``n`` initial states near rest at the origin, shape (n, 4)."""
        cfg = self.config
        scale = np.array([cfg.init_pos_std] * 2 + [cfg.init_vel_std] * 2)
        return rng.normal(size=(n, 4)) * scale

    def step(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Advance ``states`` (n, 4) by one step under ``actions`` (n, 2) (clipped)."""
        limit = self.config.action_limit
        return states @ self.A.T + np.clip(actions, -limit, limit) @ self.B.T

    def distance(self, states: np.ndarray, tasks: np.ndarray) -> np.ndarray:
        """Distance of each state's position to its task's goal, shape (n,)."""
        return np.linalg.norm(states[..., :2] - self.goals[tasks], axis=-1)

    def reward(self, states: np.ndarray, tasks: np.ndarray) -> np.ndarray:
        """Reward ``-distance to goal``."""
        return -self.distance(states, tasks)

    def success(self, trajectories: Trajectories) -> np.ndarray:
        """Whether each episode ended within ``success_threshold`` of its goal, shape (n,)."""
        final = self.distance(trajectories.final, trajectories.tasks)
        return final < self.config.success_threshold

    def rollout(
        self,
        controller: Controller,
        tasks: np.ndarray,
        initial: np.ndarray,
        *,
        rng: np.random.Generator | None = None,
        action_noise: float = 0.0,
    ) -> Trajectories:
        """Run ``controller(states, tasks) -> actions`` from ``initial`` for the horizon.

        Parameters
        ----------
        controller : callable
            Maps states (n, 4) and tasks (n,) to mean actions (n, 2).
        tasks : numpy.ndarray of int, shape (n,)
            Task of each episode.
        initial : numpy.ndarray, shape (n, 4)
            Initial states.
        rng : numpy.random.Generator, optional
            Source of the action noise (required when ``action_noise > 0``).
        action_noise : float, optional
            Standard deviation of Gaussian noise added to every action.

        Returns
        -------
        Trajectories
            States, executed actions, final states and tasks.
        """
        tasks = np.asarray(tasks, dtype=np.int64)
        n, horizon = tasks.shape[0], self.config.horizon
        limit = self.config.action_limit
        states = np.empty((n, horizon, 4))
        actions = np.empty((n, horizon, 2))
        x = np.array(initial, dtype=np.float64)
        for t in range(horizon):
            a = controller(x, tasks)
            if action_noise > 0.0:
                assert rng is not None, "action noise needs an rng"
                a = a + action_noise * rng.normal(size=a.shape)
            a = np.clip(a, -limit, limit)
            states[:, t] = x
            actions[:, t] = a
            x = x @ self.A.T + a @ self.B.T
        return Trajectories(states=states, actions=actions, final=x, tasks=tasks)


class PDExpert:
    """A noisy critically damped PD controller toward the task's goal.

    Parameters
    ----------
    env : PointMass
        The environment (goals, gains and noise come from its config).
    """

    def __init__(self, env: PointMass) -> None:
        self.env = env

    def act(self, states: np.ndarray, tasks: np.ndarray) -> np.ndarray:
        """Noise-free expert actions ``kp (g - p) - kd v``, shape (n, 2)."""
        cfg = self.env.config
        return (
            cfg.expert_kp * (self.env.goals[tasks] - states[:, :2]) - cfg.expert_kd * states[:, 2:]
        )

    def demonstrate(self, tasks: np.ndarray, rng: np.random.Generator) -> Trajectories:
        """Return one noisy demonstration per entry of ``tasks`` (randomness from ``rng``)."""
        tasks = np.asarray(tasks, dtype=np.int64)
        initial = self.env.initial_states(tasks.shape[0], rng)
        return self.env.rollout(
            self.act, tasks, initial, rng=rng, action_noise=self.env.config.expert_noise
        )


# ----------------------------------------------------------------------------------------------
# GP policy


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d, 0.0)


class GPPolicy:
    """Behavioral cloning by exact GP regression with the selector's product RBF kernel.

    One GP per action dimension; they share the kernel, hence the Gram matrix and the predictive
    variance. Zero prior mean: away from the data the policy does nothing.

    Parameters
    ----------
    task_features : numpy.ndarray, shape (T, d_c)
        Features of every task.
    state_lengthscale : float, optional
        ``l_s`` of the state factor.
    task_lengthscale : float, optional
        ``l_c`` of the task factor.
    prior_var : float, optional
        ``sigma_p^2``.
    noise_var : float, optional
        ``rho^2``, the demonstration noise (and the policy's action noise floor).
    """

    def __init__(
        self,
        task_features: np.ndarray,
        *,
        state_lengthscale: float = 1.0,
        task_lengthscale: float = 0.6,
        prior_var: float = 4.0,
        noise_var: float = 0.01,
    ) -> None:
        self.task_features = np.asarray(task_features, dtype=np.float64)
        self.state_lengthscale = float(state_lengthscale)
        self.task_lengthscale = float(task_lengthscale)
        self.prior_var = float(prior_var)
        self.noise_var = float(noise_var)
        self.task_kernel = np.exp(
            -_sqdist(self.task_features, self.task_features) / (2.0 * self.task_lengthscale**2)
        )
        self._x = np.zeros((0, 4))
        self._c = np.zeros(0, dtype=np.int64)
        self._alpha = np.zeros((0, 2))
        self._kinv = np.zeros((0, 0))

    @property
    def n_tasks(self) -> int:
        """Return the number of tasks T."""
        return int(self.task_features.shape[0])

    @property
    def n_train(self) -> int:
        """Return the number of training points."""
        return int(self._x.shape[0])

    def _state_kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.exp(-_sqdist(a, b) / (2.0 * self.state_lengthscale**2))

    def fit(self, states: np.ndarray, tasks: np.ndarray, actions: np.ndarray) -> GPPolicy:
        """Condition on demonstrated ``(state, task) -> action`` pairs.

        Parameters
        ----------
        states : numpy.ndarray, shape (n, 4)
            Demonstrated states.
        tasks : numpy.ndarray of int, shape (n,)
            Their tasks.
        actions : numpy.ndarray, shape (n, 2)
            Demonstrated actions (labels).

        Returns
        -------
        GPPolicy
            ``self``.
        """
        self._x = np.asarray(states, dtype=np.float64).reshape(-1, 4)
        self._c = np.asarray(tasks, dtype=np.int64).reshape(-1)
        y = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
        n = self._x.shape[0]
        if n == 0:
            self._alpha, self._kinv = np.zeros((0, 2)), np.zeros((0, 0))
            return self
        gram = self.prior_var * self._state_kernel(self._x, self._x)
        gram *= self.task_kernel[np.ix_(self._c, self._c)]
        gram[np.diag_indices(n)] += self.noise_var
        chol = np.linalg.cholesky(gram)
        chol_inv = np.linalg.solve(chol, np.eye(n))
        self._kinv = chol_inv.T @ chol_inv
        self._alpha = self._kinv @ y
        return self

    def _cross(self, states: np.ndarray, tasks: np.ndarray) -> np.ndarray:
        ks = self._state_kernel(states, self._x)
        return self.prior_var * ks * self.task_kernel[np.ix_(tasks, self._c)]

    def act(self, states: np.ndarray, tasks: np.ndarray) -> np.ndarray:
        """Posterior mean actions, shape (n, 2) (the deterministic policy)."""
        tasks = np.asarray(tasks, dtype=np.int64)
        if self.n_train == 0:
            return np.zeros((states.shape[0], 2))
        return self._cross(states, tasks) @ self._alpha

    def predict(self, states: np.ndarray, tasks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (n, 2) and latent posterior variance (n,) of the expert's action."""
        tasks = np.asarray(tasks, dtype=np.int64)
        if self.n_train == 0:
            return np.zeros((states.shape[0], 2)), np.full(states.shape[0], self.prior_var)
        cross = self._cross(states, tasks)
        var = self.prior_var - np.einsum("ij,ij->i", cross @ self._kinv, cross)
        return cross @ self._alpha, np.maximum(var, 0.0)

    def log_likelihood(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Log-likelihood of each trajectory's actions under the policy for every task.

        ``out[i, c] = sum_t sum_a log N(actions[i, t, a]; mean(s_t, c)_a, var(s_t, c) + rho^2)``.

        Parameters
        ----------
        states : numpy.ndarray, shape (M, L, 4)
            States of each trajectory (typically the subsampled ones the selector sees).
        actions : numpy.ndarray, shape (M, L, 2)
            The actions taken there.

        Returns
        -------
        numpy.ndarray, shape (M, T)
            Summed log-likelihoods (nats).
        """
        n_traj, length = states.shape[:2]
        q = states.reshape(-1, 4)
        acts = actions.reshape(-1, 2)
        m, n_tasks = q.shape[0], self.n_tasks
        if self.n_train == 0:
            mean = np.zeros((n_tasks, m, 2))
            var = np.full((n_tasks, m), self.prior_var)
        else:
            ks = self.prior_var * self._state_kernel(q, self._x)  # (m, n)
            cross = ks[None, :, :] * self.task_kernel[:, self._c][:, None, :]  # (T, m, n)
            flat = cross.reshape(n_tasks * m, -1)
            mean = (flat @ self._alpha).reshape(n_tasks, m, 2)
            reduce = np.einsum("ij,ij->i", flat @ self._kinv, flat).reshape(n_tasks, m)
            var = np.maximum(self.prior_var - reduce, 0.0)
        var = var + self.noise_var
        sq = np.sum((acts[None] - mean) ** 2, axis=2)
        ll = -0.5 * (sq / var + 2.0 * np.log(2.0 * np.pi * var))  # two action dimensions
        return ll.reshape(n_tasks, n_traj, length).sum(axis=2).T


# ----------------------------------------------------------------------------------------------
# The experiment


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything one run of the fine-tuning loop depends on (besides coverage, strategy, seed).

    Attributes
    ----------
    env : EnvConfig
        Environment and expert.
    rounds : int
        Fine-tuning rounds R.
    batch_size : int
        Demonstrations requested per round B.
    pretrain_demos : int
        Pre-training demonstrations of each covered task.
    eval_episodes : int
        Evaluation episodes per task (fixed initial states per seed, deterministic policy).
    subsample : int
        Keep every ``subsample``-th state of each trajectory (for the policy and the selector).
    proxies : str
        ``"pool"`` (default): the selector's pool is the demonstrations only; ``"rollouts"``: the
        demonstrations plus ``rollouts_per_task`` rollouts of the current policy for every task.
        Both gave the same AUCs here (the importance weights are one-hot either way); ``pool``
        makes requests about half as large, and the selector's GP path costs grow with them.
    rollouts_per_task : int
        Current-policy rollouts per task added to the pool in ``"rollouts"`` mode.
    rollout_noise : float
        Action-noise standard deviation of those rollouts.
    max_proxies : int
        Proxy blocks per task the selector keeps (top by importance weight; 0: all).
    state_lengthscale, task_lengthscale, prior_var, noise_var : float
        Kernel and noise of both the GP policy and the selector.
    temperature : float
        Tempering of the importance weights.
    """

    env: EnvConfig = field(default_factory=EnvConfig)
    rounds: int = 20
    batch_size: int = 1
    pretrain_demos: int = 2
    eval_episodes: int = 10
    subsample: int = 4
    proxies: str = "pool"
    rollouts_per_task: int = 1
    rollout_noise: float = 0.1
    max_proxies: int = 1
    state_lengthscale: float = 1.0
    task_lengthscale: float = 0.6
    prior_var: float = 4.0
    noise_var: float = 0.01
    temperature: float = 1.0

    def __post_init__(self) -> None:
        """Check the values."""
        if self.proxies not in ("rollouts", "pool"):
            raise ValueError(f"proxies must be 'rollouts' or 'pool', not {self.proxies!r}")
        for name in ("rounds", "batch_size", "eval_episodes", "subsample"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.pretrain_demos < 0 or self.rollouts_per_task < 0 or self.max_proxies < 0:
            raise ValueError("pretrain_demos, rollouts_per_task and max_proxies must be >= 0")


class RankGP(Protocol):
    """What the loop needs of a selector: ``Client.rank_gp`` (or the numpy reference)."""

    def __call__(self, **kwargs: Any) -> Any:
        """Rank tasks for a GP request; the answer has ``.picks``."""
        ...


@dataclass
class RunResult:
    """One run of the loop.

    Attributes
    ----------
    coverage, strategy, seed
        What was run.
    success : list of float
        Multi-task success rate before fine-tuning (index 0) and after each round.
    picks : list of list of int
        The tasks demonstrated in each round.
    seconds : float
        Wall time of the run.
    selector_seconds : float
        Time spent waiting for the selector (round trips).
    """

    coverage: int
    strategy: str
    seed: int
    success: list[float]
    picks: list[list[int]]
    seconds: float = 0.0
    selector_seconds: float = 0.0


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng([int(k) for k in key])


class _Demos:
    """The demonstrations collected so far, and the policy's training set from them."""

    def __init__(self, stride: int) -> None:
        self.stride = stride
        self.parts: list[Trajectories] = []

    def add(self, demos: Trajectories) -> None:
        self.parts.append(demos)

    @property
    def all(self) -> Trajectories:
        return Trajectories.concatenate(self.parts)

    def training_set(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        demos = self.all
        s, a = demos.subsample(self.stride)
        c = np.repeat(demos.tasks, s.shape[1])
        return s.reshape(-1, 4), c, a.reshape(-1, 2)


def evaluate(
    env: PointMass, policy: GPPolicy, initial: np.ndarray, tasks: np.ndarray
) -> np.ndarray:
    """Success rate of the deterministic policy per task, shape (T,).

    Parameters
    ----------
    env : PointMass
        The environment.
    policy : GPPolicy
        The policy (its posterior mean acts).
    initial : numpy.ndarray, shape (n, 4)
        Initial states of the evaluation episodes.
    tasks : numpy.ndarray of int, shape (n,)
        Their tasks.

    Returns
    -------
    numpy.ndarray, shape (T,)
        Fraction of successful episodes of each task.
    """
    ok = env.success(env.rollout(policy.act, tasks, initial))
    counts = np.bincount(tasks, minlength=env.n_tasks)
    return np.bincount(tasks, weights=ok.astype(np.float64), minlength=env.n_tasks) / counts


def build_request(
    config: ExperimentConfig,
    env: PointMass,
    policy: GPPolicy,
    demos: Trajectories,
    counts: np.ndarray,
    *,
    strategy: str,
    rng: np.random.Generator,
    seed: int,
) -> dict[str, Any]:
    """Build the keyword arguments of ``Client.rank_gp`` for one round.

    The pool is the demonstrations (plus, in ``"rollouts"`` mode, fresh rollouts of the current
    policy for every task), subsampled; ``traj_loglik`` is the GP policy's Gaussian
    log-likelihood of each pool trajectory's actions on those states under every task; the
    conditioning is the demonstrations, paired with their own tasks.

    Parameters
    ----------
    config : ExperimentConfig
        Experiment settings.
    env : PointMass
        The environment.
    policy : GPPolicy
        The current policy.
    demos : Trajectories
        All demonstrations so far.
    counts : numpy.ndarray of int, shape (T,)
        Demonstrations per task so far (pre-training included).
    strategy : str
        The selector objective.
    rng : numpy.random.Generator
        Source of the rollouts' initial states and noise.
    seed : int
        Seed of the ``uniform`` objective.

    Returns
    -------
    dict
        Keyword arguments for ``rank_gp``.
    """
    n_tasks, stride = env.n_tasks, config.subsample
    pool = demos
    if config.proxies == "rollouts" and config.rollouts_per_task:
        tasks = np.repeat(np.arange(n_tasks), config.rollouts_per_task)
        rollouts = env.rollout(
            policy.act,
            tasks,
            env.initial_states(tasks.shape[0], rng),
            rng=rng,
            action_noise=config.rollout_noise,
        )
        pool = Trajectories.concatenate([demos, rollouts])
    pool_s, pool_a = pool.subsample(stride)
    n_traj, length = pool_s.shape[:2]
    demo_s, _ = demos.subsample(stride)
    return {
        "pool_states": pool_s.reshape(-1, 4).astype(np.float32),
        "task_features": env.task_features.astype(np.float32),
        "pool_traj": np.repeat(np.arange(n_traj, dtype=np.uint32), length),
        "traj_task": pool.tasks.astype(np.uint32),
        "traj_loglik": policy.log_likelihood(pool_s, pool_a).astype(np.float32),
        "conditioning_states": demo_s.reshape(-1, 4).astype(np.float32),
        "conditioning_tasks": np.repeat(demos.tasks, demo_s.shape[1]).astype(np.uint32),
        "task_counts": counts.astype(np.uint32),
        "kernel": "rbf",
        "state_lengthscale": config.state_lengthscale,
        "task_lengthscale": config.task_lengthscale,
        "objective": strategy,
        "noise_var": config.noise_var,
        "prior_var": config.prior_var,
        "batch_size": config.batch_size,
        "seed": seed,
        "temperature": config.temperature,
        "max_proxies": config.max_proxies,
    }


def run_one(
    config: ExperimentConfig,
    coverage: int,
    strategy: str,
    seed: int,
    rank_gp: RankGP,
    *,
    on_round: Callable[[], None] | None = None,
) -> RunResult:
    """Run the fine-tuning loop once.

    The random streams depend only on ``seed`` (and the task and the index of the
    demonstration), not on the strategy: every strategy sees the same pre-training data, the
    same evaluation episodes, and the same demonstration whenever it asks for the same task the
    same number of times (common random numbers, so strategies differ only by their picks).

    Parameters
    ----------
    config : ExperimentConfig
        Experiment settings.
    coverage : int
        Number k of tasks (the first k goals, a contiguous arc) in the pre-training data.
    strategy : str
        ``amf``, ``vtl``, ``uniform`` or ``rebalance``.
    seed : int
        Seed of the run.
    rank_gp : callable
        ``Client.rank_gp`` of a running selector (or the numpy reference).
    on_round : callable, optional
        Called after every round (progress reporting).

    Returns
    -------
    RunResult
        The success curve and the picks.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, not {strategy!r}")
    env = PointMass(config.env)
    n_tasks = env.n_tasks
    if not 1 <= coverage <= n_tasks:
        raise ValueError(f"coverage must be in 1..{n_tasks}, got {coverage}")
    if config.pretrain_demos < 1:
        raise ValueError("pretrain_demos must be >= 1 (the pool starts from the demonstrations)")
    start = time.perf_counter()
    expert = PDExpert(env)
    policy = GPPolicy(
        env.task_features,
        state_lengthscale=config.state_lengthscale,
        task_lengthscale=config.task_lengthscale,
        prior_var=config.prior_var,
        noise_var=config.noise_var,
    )
    demos = _Demos(config.subsample)
    counts = np.zeros(n_tasks, dtype=np.int64)
    for task in range(coverage):
        for j in range(config.pretrain_demos):
            demos.add(expert.demonstrate(np.array([task]), _rng(seed, 1, task, j)))
        counts[task] += config.pretrain_demos
    fine_tune_counts = np.zeros(n_tasks, dtype=np.int64)
    eval_tasks = np.repeat(np.arange(n_tasks), config.eval_episodes)
    eval_initial = env.initial_states(eval_tasks.shape[0], _rng(seed, 3))

    policy.fit(*demos.training_set())
    success = [float(evaluate(env, policy, eval_initial, eval_tasks).mean())]
    picks: list[list[int]] = []
    selector_seconds = 0.0
    for round_index in range(config.rounds):
        request = build_request(
            config,
            env,
            policy,
            demos.all,
            counts,
            strategy=strategy,
            rng=_rng(seed, 4, round_index),
            seed=(seed * 1_000_003 + round_index) & ((1 << 64) - 1),
        )
        t0 = time.perf_counter()
        ranking = rank_gp(**request)
        selector_seconds += time.perf_counter() - t0
        chosen = [int(t) for t in np.asarray(ranking.picks).tolist()]
        if len(chosen) != config.batch_size or not all(0 <= t < n_tasks for t in chosen):
            raise RuntimeError(f"the selector answered picks {chosen}")
        for task in chosen:
            index = int(fine_tune_counts[task])
            demos.add(expert.demonstrate(np.array([task]), _rng(seed, 2, task, index)))
            fine_tune_counts[task] += 1
            counts[task] += 1
        picks.append(chosen)
        policy.fit(*demos.training_set())
        success.append(float(evaluate(env, policy, eval_initial, eval_tasks).mean()))
        if on_round is not None:
            on_round()
    return RunResult(
        coverage=coverage,
        strategy=strategy,
        seed=seed,
        success=success,
        picks=picks,
        seconds=time.perf_counter() - start,
        selector_seconds=selector_seconds,
    )


# ----------------------------------------------------------------------------------------------
# Threads, the selector process, the experiment driver


_BLAS_SETTERS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)


def _blas_handles() -> list[tuple[Any, Any]]:
    """Return the (set, get) thread-count functions of every OpenBLAS loaded here."""
    import ctypes
    import re

    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            paths = sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", maps.read())))
    except OSError:
        return []
    handles = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for setter, getter in _BLAS_SETTERS:
            if hasattr(lib, setter) and hasattr(lib, getter):
                handles.append((getattr(lib, setter), getattr(lib, getter)))
                break
    return handles


@contextmanager
def blas_threads(n: int) -> Iterator[bool]:
    """Limit numpy's OpenBLAS to ``n`` threads inside the block (best effort).

    The demo's matrices are small (a few hundred rows): BLAS threads only add synchronisation,
    and on a loaded 2-core machine they made a run 10x slower. Yields whether a limit was set.
    """
    handles = _blas_handles()
    previous = [int(get()) for _, get in handles]
    for set_threads, _ in handles:
        set_threads(int(n))
    try:
        yield bool(handles)
    finally:
        for (set_threads, _), old in zip(handles, previous, strict=True):
            set_threads(old)


def _client_rank_gp(instance: str) -> tuple[Any, RankGP]:
    """Open a client of ``instance`` and return it with its ``rank_gp``."""
    import amf_selector

    if not hasattr(amf_selector.Client, "rank_gp"):
        raise RuntimeError(
            "this amf_selector.Client has no rank_gp (GP requests): update the package, or run "
            "with --backend numpy"
        )
    client = amf_selector.Client(instance, timeout=120.0, connect_timeout=10.0)
    return client, client.rank_gp


# Per worker process: its client and progress queue.
_WORKER: dict[str, Any] = {}


def _worker_init(instance: str | None, progress: Any) -> None:
    # Spawned workers are fresh interpreters: OPENBLAS_NUM_THREADS from the parent applies.
    _WORKER["progress"] = progress
    if instance is None:
        from ._reference import reference_rank_gp

        _WORKER["rank_gp"] = reference_rank_gp
    else:
        import atexit

        client, rank_gp = _client_rank_gp(instance)
        atexit.register(client.close)  # release the iceoryx2 ports when the worker exits
        _WORKER["client"] = client
        _WORKER["rank_gp"] = rank_gp


def _worker_run(config: ExperimentConfig, coverage: int, strategy: str, seed: int) -> RunResult:
    progress = _WORKER["progress"]
    return run_one(
        config, coverage, strategy, seed, _WORKER["rank_gp"], on_round=lambda: progress.put(1)
    )


def run_experiment(
    config: ExperimentConfig,
    *,
    coverages: Sequence[int],
    seeds: Sequence[int],
    strategies: Sequence[str] = STRATEGIES,
    instance: str | None,
    workers: int = 1,
    progress: bool = True,
) -> list[RunResult]:
    """Run every (coverage, strategy, seed) combination.

    Parameters
    ----------
    config : ExperimentConfig
        Experiment settings.
    coverages : sequence of int
        Pre-trained task counts k.
    seeds : sequence of int
        Seeds (each strategy runs on the same seeds).
    strategies : sequence of str, optional
        Selector objectives.
    instance : str or None
        A running selector's instance name; ``None`` uses the numpy reference instead.
    workers : int, optional
        Worker processes (each with its own client); 1 runs in this process.
    progress : bool, optional
        Show a progress bar on stderr.

    Returns
    -------
    list of RunResult
        In the order of the combinations (coverage, then strategy, then seed).
    """
    from tqdm import tqdm

    for s in strategies:
        if s not in STRATEGIES:
            raise ValueError(f"unknown strategy {s!r}; choose from {STRATEGIES}")
    jobs = [(k, s, seed) for k in coverages for s in strategies for seed in seeds]
    bar = tqdm(total=len(jobs) * config.rounds, unit="round", disable=not progress, file=sys.stderr)
    results: list[RunResult] = []
    if workers <= 1:
        client = None
        if instance is None:
            from ._reference import reference_rank_gp

            rank_gp: RankGP = reference_rank_gp
        else:
            client, rank_gp = _client_rank_gp(instance)
        try:
            with blas_threads(1):
                for k, s, seed in jobs:
                    results.append(run_one(config, k, s, seed, rank_gp, on_round=bar.update))
        finally:
            if client is not None:
                client.close()
        bar.close()
        return results

    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn")
    saved = {v: os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    os.environ.update({v: "1" for v in saved})
    try:
        with context.Manager() as manager:
            ticks = manager.Queue()
            with ProcessPoolExecutor(
                max_workers=workers,
                mp_context=context,
                initializer=_worker_init,
                initargs=(instance, ticks),
            ) as pool:
                futures = [pool.submit(_worker_run, config, k, s, seed) for k, s, seed in jobs]
                pending = set(range(len(futures)))
                try:
                    while pending:
                        try:
                            bar.update(ticks.get(timeout=0.2))
                        except queue.Empty:
                            pass
                        for i in [i for i in pending if futures[i].done()]:
                            futures[i].result()  # raise a worker's error at once
                            pending.discard(i)
                except BaseException:
                    # An error, Ctrl-C or SIGTERM: drop the queued runs (leaving the block would
                    # otherwise wait for every one of them); the runs in progress end first.
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
                results = [f.result() for f in futures]
            while True:
                try:
                    bar.update(ticks.get_nowait())
                except queue.Empty:
                    break
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old
    bar.close()
    return results


def summarize(results: Sequence[RunResult], strategies: Sequence[str]) -> list[dict[str, Any]]:
    """Group runs by (coverage, strategy) into the ``runs`` entries of ``results.json``.

    Each entry has ``coverage``, ``strategy``, ``curve`` (mean success after each round),
    ``auc`` (mean of the curve), ``seeds`` (number of seeds), and the extras
    ``initial_success`` (before fine-tuning), ``curve_ci90`` (90% bootstrap band of the mean,
    ``[low, high]`` after each round), ``auc_ci90`` and ``per_seed`` (``seed``, ``curve``,
    ``auc``, ``initial_success``, ``picks``, ``seconds``, ``selector_seconds``).
    """
    from ._report import bootstrap_mean_ci

    groups: dict[tuple[int, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.coverage, r.strategy), []).append(r)
    order = {s: i for i, s in enumerate(strategies)}
    runs = []
    for (k, s), group in sorted(groups.items(), key=lambda kv: (kv[0][0], order.get(kv[0][1], 99))):
        group = sorted(group, key=lambda r: r.seed)
        curves = np.array([r.success[1:] for r in group])
        aucs = curves.mean(axis=1)
        low, high = bootstrap_mean_ci(curves)
        auc_low, auc_high = bootstrap_mean_ci(aucs)
        runs.append(
            {
                "coverage": k,
                "strategy": s,
                "curve": [round(float(v), 6) for v in curves.mean(axis=0)],
                "auc": round(float(aucs.mean()), 6),
                "seeds": len(group),
                "initial_success": round(float(np.mean([r.success[0] for r in group])), 6),
                "curve_ci90": [
                    [round(float(v), 6) for v in low],
                    [round(float(v), 6) for v in high],
                ],
                "auc_ci90": [round(float(auc_low), 6), round(float(auc_high), 6)],
                "per_seed": [
                    {
                        "seed": r.seed,
                        "curve": [round(v, 6) for v in r.success[1:]],
                        "auc": round(float(np.mean(r.success[1:])), 6),
                        "initial_success": round(r.success[0], 6),
                        "picks": r.picks,
                        "seconds": round(r.seconds, 4),
                        "selector_seconds": round(r.selector_seconds, 4),
                    }
                    for r in group
                ],
            }
        )
    return runs


# ----------------------------------------------------------------------------------------------
# Command line


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m amf_selector.demo.integrator",
        description=(
            "Active fine-tuning of a GP policy on a 2D double integrator (the didactic experiment "
            "of 'Active Fine-Tuning of Multi-Task Policies'). The policy is pre-trained on "
            "demonstrations of only k of the goals; each round the selector picks which goal the "
            "expert demonstrates next (AMF, VTL, uniform, or privileged rebalancing by "
            "demonstration counts). Writes DIR/results.json and DIR/success.png and prints the "
            "area under the success curve (AUC) per strategy and coverage."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add = parser.add_argument
    add("--out", required=True, type=Path, metavar="DIR", help="output directory")
    add(
        "--full",
        action="store_true",
        help=f"the paper's sweep: coverage 1..T and {FULL_SEEDS} seeds (unless given explicitly)",
    )
    add(
        "--coverage",
        type=int,
        nargs="+",
        metavar="K",
        default=None,
        help=f"pre-trained task counts k (default {' '.join(map(str, DEFAULT_COVERAGE))})",
    )
    add("--seeds", type=int, default=None, help=f"seeds per setting (default {DEFAULT_SEEDS})")
    add("--first-seed", type=int, default=0, help="seeds are first-seed, first-seed+1, ...")
    add("--rounds", type=int, default=20, help="fine-tuning rounds R")
    add("--batch-size", type=int, default=1, help="demonstrations per round B")
    add(
        "--strategies",
        nargs="+",
        choices=STRATEGIES,
        default=list(STRATEGIES),
        help="selector objectives to compare",
    )
    add("--tasks", type=int, default=12, help="number of goals T on the circle")
    add("--pretrain-demos", type=int, default=2, help="pre-training demos per covered task")
    add("--eval-episodes", type=int, default=10, help="evaluation episodes per task")
    add("--success-threshold", type=float, default=0.1, help="final distance counted a success")
    add(
        "--proxies",
        choices=("pool", "rollouts"),
        default="pool",
        help="the selector's trajectory pool: the demonstrations (pool), or the demonstrations "
        "plus current-policy rollouts of every task (rollouts)",
    )
    add("--rollouts-per-task", type=int, default=1, help="current-policy rollouts per task")
    add("--max-proxies", type=int, default=1, help="proxy blocks per task (0: all)")
    add("--subsample", type=int, default=4, help="keep every n-th state of a trajectory")
    add("--state-lengthscale", type=float, default=1.0, help="RBF lengthscale l_s on states")
    add("--task-lengthscale", type=float, default=0.6, help="RBF lengthscale l_c on task features")
    add("--prior-var", type=float, default=4.0, help="kernel prior variance sigma_p^2")
    add("--noise-var", type=float, default=0.01, help="demonstration noise variance rho^2")
    add("--temperature", type=float, default=1.0, help="tempering of the importance weights")
    add(
        "--instance",
        default=None,
        help="instance name of a running `amf-selector serve`; default: start one",
    )
    add(
        "--selector-bin",
        type=Path,
        default=None,
        help="selector executable to start (default: $AMF_SELECTOR_BIN, else the repository's "
        "target/release/amf-selector, else amf-selector on PATH)",
    )
    add(
        "--backend",
        choices=("selector", "numpy"),
        default="selector",
        help="numpy: rank with the demo's dense numpy reference instead of a selector (checking)",
    )
    add(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes, each with its own client",
    )
    add("--quiet", action="store_true", help="no progress bar")
    return parser


def _config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    env = EnvConfig(n_tasks=args.tasks, success_threshold=args.success_threshold)
    return ExperimentConfig(
        env=env,
        rounds=args.rounds,
        batch_size=args.batch_size,
        pretrain_demos=args.pretrain_demos,
        eval_episodes=args.eval_episodes,
        subsample=args.subsample,
        proxies=args.proxies,
        rollouts_per_task=args.rollouts_per_task,
        max_proxies=args.max_proxies,
        state_lengthscale=args.state_lengthscale,
        task_lengthscale=args.task_lengthscale,
        prior_var=args.prior_var,
        noise_var=args.noise_var,
        temperature=args.temperature,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the experiment from the command line; return the exit status."""
    from ._report import format_table, plot_success

    parser = _parser()
    args = parser.parse_args(argv)
    try:
        config = _config_from_args(args)
    except ValueError as err:
        parser.error(str(err))
    n_tasks = config.env.n_tasks
    coverages = args.coverage
    if coverages is None:
        coverages = list(range(1, n_tasks + 1)) if args.full else list(DEFAULT_COVERAGE)
    bad = [k for k in coverages if not 1 <= k <= n_tasks]
    if bad:
        parser.error(f"--coverage must be in 1..{n_tasks} (got {bad})")
    coverages = sorted(set(coverages))
    n_seeds = args.seeds if args.seeds is not None else FULL_SEEDS if args.full else DEFAULT_SEEDS
    if n_seeds < 1:
        parser.error("--seeds must be >= 1")
    seeds = list(range(args.first_seed, args.first_seed + n_seeds))
    strategies = list(dict.fromkeys(args.strategies))
    args.out.mkdir(parents=True, exist_ok=True)

    n_runs = len(coverages) * len(strategies) * n_seeds
    print(
        f"2D integrator: T={n_tasks} goals, coverage {coverages}, {n_seeds} seeds, "
        f"{config.rounds} rounds x {config.batch_size} demos, strategies {strategies} "
        f"({n_runs} runs, {args.workers} workers, backend {args.backend})",
        flush=True,
    )
    start = time.perf_counter()
    try:
        with _selector_for(args) as instance:
            results = run_experiment(
                config,
                coverages=coverages,
                seeds=seeds,
                strategies=strategies,
                instance=instance,
                workers=args.workers,
                progress=not args.quiet,
            )
    except (FileNotFoundError, RuntimeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    wall = time.perf_counter() - start

    runs = summarize(results, strategies)
    payload = {
        "runs": runs,
        "config": {
            **asdict(config),
            "coverage": coverages,
            "seeds": seeds,
            "strategies": strategies,
            "backend": args.backend,
            "workers": args.workers,
            "pretrained_tasks": "the first k goals (a contiguous arc)",
            "auc": "mean multi-task success after rounds 1..R",
        },
        "timings": {
            "wall_seconds": round(wall, 3),
            "run_seconds_total": round(sum(r.seconds for r in results), 3),
            "selector_seconds_total": round(sum(r.selector_seconds for r in results), 3),
            "rounds_total": len(results) * config.rounds,
        },
    }
    results_path = args.out / "results.json"
    results_path.write_text(json.dumps(payload, indent=1) + "\n", encoding="utf-8")
    plot_path = args.out / "success.png"
    plotted = plot_success(
        runs, strategies, plot_path, batch_size=config.batch_size, n_tasks=n_tasks
    )

    print()
    print(
        f"AUC = mean multi-task success over rounds 1..{config.rounds} "
        f"({n_seeds} seeds; differences paired by seed, 90% bootstrap CI)"
    )
    print(format_table(runs, strategies))
    print()
    per_round = (
        1e3
        * payload["timings"]["selector_seconds_total"]
        / max(1, payload["timings"]["rounds_total"])
    )
    print(f"wall time {wall:.1f} s; ranking {per_round:.2f} ms per round on average (round trip)")
    print(f"wrote {results_path}")
    if plotted:
        print(f"wrote {plot_path}")
    else:
        print("matplotlib is not installed: no plot (pip install matplotlib)", file=sys.stderr)
    return 0


@contextmanager
def _selector_for(args: argparse.Namespace) -> Iterator[str | None]:
    if args.backend == "numpy":
        yield None
    elif args.instance is not None:
        yield args.instance
    else:
        binary = args.selector_bin or default_selector_binary()
        with selector_process(binary, f"amf-demo-{os.getpid()}-{uuid.uuid4().hex[:6]}") as name:
            yield name


if __name__ == "__main__":
    exit_on_sigterm()  # children (selector, workers) stop with this process
    sys.exit(main())
