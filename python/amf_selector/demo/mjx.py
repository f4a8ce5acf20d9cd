"""Active multi-task fine-tuning of a JAX MLP policy in MJX, with the real selector picking tasks.

A Gaussian MLP policy is pre-trained by behavioural cloning on expert demonstrations of only half
of the tasks of :class:`~amf_selector.demo.mjx_env.ReachEnv` (a mismatch with the target: all
tasks, uniformly). Then, round by round:

1. roll out the current policy on every task in MJX (``jit(vmap(scan))``): deterministic
   episodes to measure success, and sampled ones that join the pool;
2. embed every pool state paired with every task (the loss gradient w.r.t. the last layer,
   ``expected`` label, :class:`amf_selector.jax.Embedder`), chunk by chunk into a host buffer;
3. compute the importance log-likelihoods ``sum_t log pi(a_t | s_t, c)`` of every pool
   trajectory under every task;
4. send a pool request (:meth:`amf_selector.Client.rank_pool`) to the selector process, with the
   demonstrations so far as conditioning; it answers with a batch of tasks;
5. ask the scripted expert for one demonstration of each picked task;
6. fine-tune on all demonstrations collected so far, with the adaptive prior
   ``pi = alpha(c) pi_theta + (1 - alpha(c)) pi_0`` holding off forgetting
   (:mod:`amf_selector.jax.policy`);
7. evaluate success on every task.

Strategies: ``amf``, ``uniform`` and ``rebalance`` (fewest demonstrations first, counting the
privileged pre-training counts) fine-tune with the adaptive prior; ``amf-noprior`` and
``uniform-noprior`` without it (plain BC of ``pi_theta``). All strategies of a seed start from the
same pre-trained policy and draw demonstrations from the same expert episodes.

Run ``python -m amf_selector.demo.mjx --out DIR`` (it starts its own selector from
``$AMF_SELECTOR_BIN`` or the repository's ``target/release/amf-selector`` unless ``--instance``
names a running one). It writes ``DIR/results.json`` (``{"runs": [{"strategy", "curve", "auc",
"seeds", ...}], ...}``) and ``DIR/success.png``, and prints a table and throughput figures.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import amf_selector

from ..jax import Embedder
from ..jax.policy import (
    AdaptivePrior,
    bc_loss,
    init_mlp_policy,
    make_trainer,
    mixture_log_prob,
    mixture_loss,
    mixture_mode,
    mixture_sample,
    mlp_features,
)
from ..process import exit_on_sigterm, selector_process
from .mjx_env import ACTION_DIM, ReachConfig, ReachEnv, Rollouts

__all__ = [
    "STRATEGIES",
    "ExperimentConfig",
    "Worker",
    "main",
    "run_experiment",
    "selector_process",
]

#: strategy name -> (selector objective, adaptive prior on?)
STRATEGIES: dict[str, tuple[str, bool]] = {
    "amf": ("amf", True),
    "uniform": ("uniform", True),
    "rebalance": ("rebalance", True),
    "amf-noprior": ("amf", False),
    "uniform-noprior": ("uniform", False),
}
# alpha logit that makes the mixture pi_theta alone (log sigmoid(-1e4) = -1e4 in float32).
_NO_PRIOR_LOGIT = 1.0e4
_LOG_STD_MIN = math.log(0.05)


@dataclass(frozen=True)
class ExperimentConfig:
    """Parameters of the experiment (the defaults are the ``--out`` default run).

    Attributes
    ----------
    env : ReachConfig
        The environment.
    strategies : tuple of str
        Names from :data:`STRATEGIES`.
    seeds : int
        Independent repetitions (each with its own pre-trained policy and expert episodes).
    rounds : int
        Fine-tuning rounds R.
    batch_size : int
        Demonstrations per round B (the selector's greedy batch).
    pretrain_tasks : tuple of int or None
        Tasks seen in pre-training (default: the first half).
    pretrain_demos : int
        Demonstrations of each pre-training task.
    hidden : tuple of int
        Hidden widths of the MLP (the last is the last-layer input size H).
    pretrain_steps, finetune_steps : int
        Full-batch Adam steps of pre-training and of each fine-tuning round.
    pretrain_lr, finetune_lr : float
        Adam learning rates.
    alpha0, prior_strength : float
        The adaptive prior (:class:`~amf_selector.jax.policy.AdaptivePrior`).
    alpha_lr : float
        Adam learning rate of the per-task ``alpha`` logits.
    eval_episodes : int
        Deterministic episodes per task for the success rate.
    pool_rollouts : int
        Sampled rollouts of the current policy per task added to the pool each round.
    state_stride : int
        Every ``state_stride``-th state of a trajectory enters the pool.
    noise_var, prior_var : float
        rho^2 and sigma_p^2 of the selector.
    temperature : float
        Tempering of the importance weights.
    label : str
        Embedding label (``expected``, ``sampled``).
    chunk_rows : int
        Rows per embedding chunk.
    embed_params : str or tuple of str
        What the embeddings differentiate (``amf_selector.jax.Embedder(params=...)``):
        ``"last"`` (the last layer), ``"all"``, or leaf paths such as ``("torso/1", "head")``.
    sketch : int or None
        Width of the seeded CountSketch of the embeddings (None: exact rows).
    sketch_seed : int
        Seed of the sketch (the same for every round: one space per run).
    """

    env: ReachConfig = field(default_factory=ReachConfig)
    strategies: tuple[str, ...] = tuple(STRATEGIES)
    seeds: int = 10
    rounds: int = 10
    batch_size: int = 2
    pretrain_tasks: tuple[int, ...] | None = None
    pretrain_demos: int = 3
    hidden: tuple[int, ...] = (64, 64)
    pretrain_steps: int = 1500
    finetune_steps: int = 300
    pretrain_lr: float = 3e-3
    finetune_lr: float = 1e-3
    alpha0: float = 0.2
    prior_strength: float = 1.0
    alpha_lr: float = 0.02
    eval_episodes: int = 8
    pool_rollouts: int = 1
    state_stride: int = 4
    noise_var: float = 0.1
    prior_var: float = 1.0
    temperature: float = 1.0
    label: str = "expected"
    chunk_rows: int = 1024
    embed_params: str | tuple[str, ...] = "last"
    sketch: int | None = None
    sketch_seed: int = 0

    def __post_init__(self) -> None:
        """Check names and ranges."""
        unknown = [s for s in self.strategies if s not in STRATEGIES]
        if unknown:
            raise ValueError(f"unknown strategies {unknown}; known are {list(STRATEGIES)}")
        for name in ("seeds", "rounds", "batch_size", "pretrain_demos", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.pool_rollouts < 0 or self.state_stride < 1:
            raise ValueError("pool_rollouts must be >= 0 and state_stride >= 1")

    @property
    def pretrained(self) -> tuple[int, ...]:
        """The pre-training tasks."""
        if self.pretrain_tasks is not None:
            return tuple(self.pretrain_tasks)
        return tuple(range(self.env.n_tasks // 2))


@dataclass
class Timer:
    """Accumulated seconds and counts of the stages of the loop.

    The first call of each stage compiles its JAX functions: it is kept apart in ``first``
    (seconds including the jit) and left out of ``seconds`` and ``counts``, so rates are those
    of the compiled steady state.
    """

    seconds: dict[str, float] = field(default_factory=dict)
    counts: dict[str, float] = field(default_factory=dict)
    calls: dict[str, int] = field(default_factory=dict)
    first: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str, count: float = 0.0) -> Iterator[None]:
        """Time a block and add ``count`` items (env steps, rows) to the stage."""
        start = time.perf_counter()
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            if name not in self.first:
                self.first[name] = elapsed
            else:
                self.seconds[name] = self.seconds.get(name, 0.0) + elapsed
                self.counts[name] = self.counts.get(name, 0.0) + count
                self.calls[name] = self.calls.get(name, 0) + 1

    def add(self, name: str, seconds: float, count: float = 0.0) -> None:
        """Add a measured duration."""
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds
        self.counts[name] = self.counts.get(name, 0.0) + count
        self.calls[name] = self.calls.get(name, 0) + 1


@dataclass
class RunResult:
    """One strategy on one seed."""

    strategy: str
    seed: int
    initial: float
    curve: list[float]
    final_per_task: list[float]
    picks: list[list[int]]
    effective_sample_size: list[list[float]]
    alpha_final: list[float]
    seconds: float


class Worker:
    """The JAX side of the experiment: compiled rollouts, embeddings, likelihoods and training.

    Every function is compiled once per process (fixed shapes, padded where sizes vary), so the
    whole experiment pays the jit cost once.

    Parameters
    ----------
    config : ExperimentConfig
        The experiment.
    """

    def __init__(self, config: ExperimentConfig) -> None:
        self.config = config
        self.env = ReachEnv(config.env)
        cfg, env = config, self.env
        self.n_tasks = env.n_tasks
        self.horizon = cfg.env.horizon
        self.timer = Timer()
        t = self.n_tasks

        def act(
            params: Any, obs: jax.Array, task: jax.Array, sample: jax.Array, key: jax.Array
        ) -> jax.Array:
            # One compiled rollout for greedy evaluation and sampled pool episodes.
            theta, prior, logits = params["theta"], params["prior"], params["alpha_logit"]
            greedy = mixture_mode(theta, prior, logits, obs, task)
            drawn = mixture_sample(key, theta, prior, logits, obs, task)
            return jnp.where(sample > 0, drawn, greedy)

        self._policy_rollout = env.make_rollout(act)
        self._expert_rollout = env.make_expert_rollout()
        self.embedder = Embedder(
            mlp_features,
            head_params=lambda p: p["head"],
            label=cfg.label,
            chunk_rows=cfg.chunk_rows,
            params=cfg.embed_params,
            sketch=cfg.sketch,
            sketch_seed=cfg.sketch_seed,
        )

        def loglik(
            theta: Any, prior: Any, logits: jax.Array, states: jax.Array, actions: jax.Array
        ) -> jax.Array:
            def for_task(c: jax.Array) -> jax.Array:
                obs = env.observe(states, c)
                return jnp.sum(mixture_log_prob(theta, prior, logits, obs, c, actions), axis=-1)

            return jax.vmap(for_task, out_axes=1)(jnp.arange(t))

        self._loglik = jax.jit(loglik)
        self._loglik_chunk = 32

        def project(p: Any) -> Any:
            theta = p["theta"] if "theta" in p else p
            head = theta["head"]
            ls = head["log_std"]["bias"]
            new_head = {
                **head,
                "log_std": {**head["log_std"], "bias": jnp.maximum(ls, _LOG_STD_MIN)},
            }
            theta = {**theta, "head": new_head}
            return {**p, "theta": theta} if "theta" in p else theta

        prior_cfg = AdaptivePrior(cfg.alpha0, cfg.prior_strength)
        self.prior_cfg = prior_cfg

        def pre_loss(params: Any, obs: Any, actions: Any, mask: Any) -> jax.Array:
            return bc_loss(params, obs, actions, mask)

        def ft_noprior(trainable: Any, prior: Any, obs: Any, act_: Any, tasks: Any, mask: Any):
            return bc_loss(trainable["theta"], obs, act_, mask)

        def ft_prior(trainable: Any, prior: Any, obs: Any, act_: Any, tasks: Any, mask: Any):
            return mixture_loss(
                trainable, prior, obs, act_, tasks, mask, prior_cfg.logit0, prior_cfg.strength
            )

        self._pretrain = make_trainer(
            pre_loss, steps=cfg.pretrain_steps, lr=cfg.pretrain_lr, project=project
        )
        self._finetune = {
            True: make_trainer(
                ft_prior,
                steps=cfg.finetune_steps,
                lr=cfg.finetune_lr,
                lr_overrides={"alpha_logit": cfg.alpha_lr},
                project=project,
            ),
            False: make_trainer(
                ft_noprior, steps=cfg.finetune_steps, lr=cfg.finetune_lr, project=project
            ),
        }
        self.ft_capacity = cfg.rounds * cfg.batch_size * self.horizon
        self.obs_dim, self.action_dim = env.obs_dim, ACTION_DIM

    # ------------------------------------------------------------------------------------------
    # Rollouts

    def expert_demos(self, tasks: np.ndarray, key: jax.Array) -> Rollouts:
        """Expert demonstrations of ``tasks`` (one episode each)."""
        with self.timer.stage("expert rollouts", len(tasks) * self.horizon):
            out = self._expert_rollout(jnp.asarray(tasks, jnp.int32), key)
            return jax.block_until_ready(out).to_numpy()

    def policy_rollouts(
        self, policy: dict[str, Any], key: jax.Array
    ) -> tuple[np.ndarray, np.ndarray, Rollouts]:
        """Deterministic evaluation episodes and sampled pool episodes of every task.

        Returns
        -------
        success : numpy.ndarray, shape (T,)
            Success rate of each task over ``eval_episodes`` deterministic episodes.
        final_distance : numpy.ndarray, shape (T,)
            Mean final distance to the goal per task.
        pool : Rollouts
            ``pool_rollouts`` sampled episodes per task.
        """
        cfg, t = self.config, self.n_tasks
        eval_tasks = np.repeat(np.arange(t), cfg.eval_episodes)
        pool_tasks = np.repeat(np.arange(t), cfg.pool_rollouts)
        tasks = np.concatenate([eval_tasks, pool_tasks]).astype(np.int32)
        flags = (np.arange(len(tasks)) >= len(eval_tasks)).astype(np.int32)
        with self.timer.stage("policy rollouts", len(tasks) * self.horizon):
            out = self._policy_rollout(policy, tasks, key, flags)
            out = jax.block_until_ready(out).to_numpy()
        n_eval = len(eval_tasks)
        ok = self.env.success(out.final[:n_eval], eval_tasks).reshape(t, -1).mean(axis=1)
        dist = self.env.final_distance(out.final[:n_eval], eval_tasks).reshape(t, -1).mean(1)
        return ok, dist, out.take(slice(n_eval, None))

    # ------------------------------------------------------------------------------------------
    # Training

    def pretrain(self, demos: Rollouts, key: jax.Array) -> dict[str, Any]:
        """Behavioural cloning of a fresh policy on ``demos``: the frozen ``pi_0``."""
        params = init_mlp_policy(key, self.obs_dim, self.action_dim, self.config.hidden)
        obs, actions, _ = self._flatten(demos)
        mask = np.ones(obs.shape[0], np.float32)
        with self.timer.stage("pre-training"):
            params, _ = self._pretrain(params, obs, actions, mask)
            return jax.block_until_ready(params)

    def _flatten(self, demos: Rollouts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows (obs, action, task) of every step of ``demos``, built on the host."""
        tasks = np.repeat(np.asarray(demos.tasks, np.int32), self.horizon)
        states = np.asarray(demos.states, np.float32).reshape(-1, 4)
        obs = np.concatenate([states, self.env.task_features[tasks]], axis=1)
        return obs, np.asarray(demos.actions, np.float32).reshape(-1, 2), tasks

    def finetune(
        self, policy: dict[str, Any], demos: Rollouts, adaptive_prior: bool
    ) -> dict[str, Any]:
        """Continue training ``pi_theta`` (and ``alpha``) on the fine-tuning demonstrations.

        The rows are padded to a fixed capacity with a zero mask (one compile for all rounds).
        """
        obs, actions, tasks = self._flatten(demos)
        n, cap = obs.shape[0], self.ft_capacity
        pad = cap - n
        obs = np.concatenate([obs, np.zeros((pad, obs.shape[1]), np.float32)])
        actions = np.concatenate([actions, np.zeros((pad, actions.shape[1]), np.float32)])
        tasks = np.concatenate([tasks, np.zeros(pad, np.int32)])
        mask = (np.arange(cap) < n).astype(np.float32)
        trainable = {"theta": policy["theta"], "alpha_logit": policy["alpha_logit"]}
        with self.timer.stage("fine-tuning" + ("" if adaptive_prior else " (no prior)")):
            trainable, _ = self._finetune[adaptive_prior](
                trainable, policy["prior"], obs, actions, tasks, mask
            )
            trainable = jax.block_until_ready(trainable)
        logits = trainable["alpha_logit"] if adaptive_prior else policy["alpha_logit"]
        return {**policy, "theta": trainable["theta"], "alpha_logit": logits}

    # ------------------------------------------------------------------------------------------
    # The pool request

    def pool_arrays(
        self,
        policy: dict[str, Any],
        pool: Rollouts,
        n_demos: int,
        key: jax.Array | None = None,
        embedder: Embedder | None = None,
    ) -> dict[str, np.ndarray]:
        """Embeddings, trajectory ids and importance log-likelihoods of a pool.

        The first ``n_demos`` trajectories of ``pool`` are demonstrations (their states paired
        with their own task are the conditioning rows); the rest are policy rollouts.
        ``embedder`` replaces the worker's own (e.g. to rank the same pool in another space).
        """
        cfg, t = self.config, self.n_tasks
        embedder = embedder or self.embedder
        stride = cfg.state_stride
        states = np.asarray(pool.states)[:, ::stride]  # (M, L_s, 4)
        m, ls = states.shape[:2]
        flat = states.reshape(-1, 4).astype(np.float32)
        s = m * ls
        d = embedder.dim(policy["theta"], (self.obs_dim,))
        embeddings = np.empty((t, s, d), np.float32)
        with self.timer.stage("embeddings", t * s):
            # Every (task, state) pair at once: row c * S + s of the [T * S, d] view.
            # Built on the host: shapes change every round, eager device ops would recompile.
            features = np.repeat(self.env.task_features, s, axis=0)
            obs = np.concatenate([np.tile(flat, (t, 1)), features], axis=1)
            embedder.write(policy["theta"], obs, embeddings.reshape(t * s, d), key=key)
        with self.timer.stage("log-likelihoods", m * t * self.horizon):
            loglik = self._pool_loglik(policy, pool)
        pool_traj = np.repeat(np.arange(m, dtype=np.uint32), ls)
        traj_task = np.asarray(pool.tasks, np.uint32)
        demo_rows = pool_traj < n_demos
        conditioning = embeddings[traj_task[pool_traj[demo_rows]], np.flatnonzero(demo_rows)]
        return {
            "pool_embeddings": embeddings,
            "pool_traj": pool_traj,
            "traj_task": traj_task,
            "traj_loglik": loglik,
            "conditioning": conditioning,
        }

    def _pool_loglik(self, policy: dict[str, Any], pool: Rollouts) -> np.ndarray:
        m, chunk = len(pool), self._loglik_chunk
        out = np.empty((m, self.n_tasks), np.float32)
        states, actions = np.asarray(pool.states), np.asarray(pool.actions)
        for start in range(0, m, chunk):
            stop = min(start + chunk, m)
            s = np.zeros((chunk, *states.shape[1:]), np.float32)
            a = np.zeros((chunk, *actions.shape[1:]), np.float32)
            s[: stop - start], a[: stop - start] = states[start:stop], actions[start:stop]
            ll = self._loglik(policy["theta"], policy["prior"], policy["alpha_logit"], s, a)
            out[start:stop] = np.asarray(ll)[: stop - start]
        return out


def _concat(parts: Sequence[Rollouts]) -> Rollouts:
    parts = [p for p in parts if len(p)]
    return Rollouts(
        np.concatenate([p.states for p in parts]),
        np.concatenate([p.actions for p in parts]),
        np.concatenate([p.final for p in parts]),
        np.concatenate([np.asarray(p.tasks) for p in parts]).astype(np.int32),
    )


@dataclass
class SeedSetup:
    """What every strategy of one seed shares: pi_0 and the expert's episodes."""

    seed: int
    prior: dict[str, Any]
    pretrain: Rollouts
    pretrain_counts: np.ndarray
    bank: dict[int, Rollouts]
    initial_success: np.ndarray


def prepare_seed(worker: Worker, seed: int) -> SeedSetup:
    """Pre-train ``pi_0`` on demonstrations of the pre-training tasks; draw the expert bank."""
    cfg, t = worker.config, worker.n_tasks
    key = jax.random.key(seed)
    k_pre, k_bank, k_init = jax.random.split(key, 3)
    pre_tasks = np.repeat(np.asarray(cfg.pretrained, np.int32), cfg.pretrain_demos)
    per_task = cfg.rounds * cfg.batch_size
    bank_tasks = np.repeat(np.arange(t, dtype=np.int32), per_task)
    demos = worker.expert_demos(np.concatenate([pre_tasks, bank_tasks]), k_bank)
    pretrain = demos.take(slice(0, len(pre_tasks)))
    rest = demos.take(slice(len(pre_tasks), None))
    bank = {c: rest.take(slice(c * per_task, (c + 1) * per_task)) for c in range(t)}
    prior = worker.pretrain(pretrain, k_pre)
    counts = np.bincount(pre_tasks, minlength=t).astype(np.uint32)
    return SeedSetup(seed, prior, pretrain, counts, bank, np.zeros(t))


@dataclass(frozen=True)
class RoundView:
    """What an observer of :func:`run_strategy` sees after each round's ranking."""

    worker: Worker
    round: int
    policy: dict[str, Any]
    pool: Rollouts
    n_demos: int
    ranking: amf_selector.Ranking
    request: dict[str, Any]  # the rank_pool keywords besides the pool arrays


def run_strategy(
    worker: Worker,
    setup: SeedSetup,
    strategy: str,
    client: amf_selector.Client,
    observer: Callable[[RoundView], None] | None = None,
) -> RunResult:
    """Run the fine-tuning rounds of one strategy on one seed against the selector.

    ``observer`` (optional) is called with a :class:`RoundView` after every ranking, before
    the demonstrations are collected (e.g. to rank the same pool in another space).
    """
    cfg, t = worker.config, worker.n_tasks
    objective, adaptive = STRATEGIES[strategy]
    start = time.perf_counter()
    logits = (
        worker.prior_cfg.init_logits(t) if adaptive else jnp.full((t,), _NO_PRIOR_LOGIT)
    ).astype(jnp.float32)
    policy = {"theta": setup.prior, "prior": setup.prior, "alpha_logit": logits}
    key = jax.random.fold_in(jax.random.key(setup.seed), 1000 + list(STRATEGIES).index(strategy))
    used = np.zeros(t, np.int64)
    ft_demos: list[Rollouts] = []
    counts = setup.pretrain_counts.astype(np.uint32).copy()
    curve: list[float] = []
    picks_log: list[list[int]] = []
    ess_log: list[list[float]] = []
    key, k_eval = jax.random.split(key)
    success, _, pool_rollouts = worker.policy_rollouts(policy, k_eval)
    initial = float(success.mean())
    for rnd in range(cfg.rounds):
        demos = _concat([setup.pretrain, *ft_demos])
        pool = _concat([demos, pool_rollouts])
        key, k_embed = jax.random.split(key)
        arrays = worker.pool_arrays(policy, pool, n_demos=len(demos), key=k_embed)
        request = {
            "task_counts": counts.copy(),
            "objective": objective,
            "noise_var": cfg.noise_var,
            "prior_var": cfg.prior_var,
            "batch_size": cfg.batch_size,
            "seed": setup.seed * 1000 + rnd,
            "temperature": cfg.temperature,
        }
        call_start = time.perf_counter()
        ranking = client.rank_pool(**arrays, **request)
        call = time.perf_counter() - call_start
        tm = ranking.timings
        payload = sum(np.asarray(v).nbytes for v in arrays.values()) + counts.nbytes
        worker.timer.add("selector call", call, payload)
        worker.timer.add("selector round trip", tm.get("round_trip", 0.0), 1)
        worker.timer.add("selector compute", tm.get("compute", 0.0), 1)
        worker.timer.add("selector decode+encode", tm.get("decode", 0.0) + tm.get("encode", 0.0), 1)
        if observer is not None:
            observer(RoundView(worker, rnd, policy, pool, len(demos), ranking, request))
        picks = [int(p) for p in ranking.picks]
        picks_log.append(picks)
        ess_log.append([float(e) for e in ranking.diagnostics.effective_sample_size])
        new = []
        for c in picks:
            new.append(setup.bank[c].take(slice(used[c], used[c] + 1)))
            used[c] += 1
            counts[c] += 1
        ft_demos.extend(new)
        policy = worker.finetune(policy, _concat(ft_demos), adaptive)
        key, k_eval = jax.random.split(key)
        success, _, pool_rollouts = worker.policy_rollouts(policy, k_eval)
        curve.append(float(success.mean()))
    alpha = np.asarray(jax.nn.sigmoid(policy["alpha_logit"]), np.float64)
    return RunResult(
        strategy=strategy,
        seed=setup.seed,
        initial=initial,
        curve=curve,
        final_per_task=[float(s) for s in success],
        picks=picks_log,
        effective_sample_size=ess_log,
        alpha_final=[float(a) for a in alpha],
        seconds=time.perf_counter() - start,
    )


# ----------------------------------------------------------------------------------------------
# Experiment, summary, report


def run_experiment(
    config: ExperimentConfig,
    instance: str,
    *,
    progress: Any = None,
    observer: Callable[[RoundView], None] | None = None,
) -> tuple[list[RunResult], Worker]:
    """Run every strategy on every seed against the selector ``instance``."""
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    worker = Worker(config)
    results: list[RunResult] = []
    with amf_selector.Client(instance, timeout=120.0) as client:
        for seed in range(config.seeds):
            setup = prepare_seed(worker, seed)
            for strategy in config.strategies:
                result = run_strategy(worker, setup, strategy, client, observer)
                results.append(result)
                say(
                    f"[{time.perf_counter() - t0:6.1f} s] seed {seed} {strategy:<16} "
                    f"success {result.initial:.2f} -> {result.curve[-1]:.2f}  "
                    f"auc {np.mean(result.curve):.3f}  ({result.seconds:.1f} s)"
                )
    return results, worker


def _mean_ci(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and a normal 95% confidence band over axis 0."""
    mean = values.mean(axis=0)
    n = values.shape[0]
    half = 1.96 * values.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.zeros_like(mean)
    return mean, mean - half, mean + half


def summarize(results: Sequence[RunResult], strategies: Sequence[str]) -> list[dict[str, Any]]:
    """One record per strategy: mean curve over seeds, AUC, confidence band, picks."""
    runs = []
    for strategy in strategies:
        rs = [r for r in results if r.strategy == strategy]
        if not rs:
            continue
        curves = np.array([r.curve for r in rs])
        mean, low, high = _mean_ci(curves)
        aucs = curves.mean(axis=1)
        auc_mean, auc_low, auc_high = _mean_ci(aucs[:, None])
        picks = np.zeros(len(rs[0].final_per_task), np.int64)
        for r in rs:
            for p in r.picks:
                np.add.at(picks, p, 1)
        objective, adaptive = STRATEGIES[strategy]
        runs.append(
            {
                "strategy": strategy,
                "objective": objective,
                "adaptive_prior": adaptive,
                "curve": [float(v) for v in mean],
                "curve_ci_low": [float(v) for v in low],
                "curve_ci_high": [float(v) for v in high],
                "auc": float(auc_mean[0]),
                "auc_ci": [float(auc_low[0]), float(auc_high[0])],
                "auc_per_seed": [float(a) for a in aucs],
                "initial": float(np.mean([r.initial for r in rs])),
                "final_per_task": [float(v) for v in np.mean([r.final_per_task for r in rs], 0)],
                "picks_per_task": [int(v) for v in picks],
                "alpha_final": [float(v) for v in np.mean([r.alpha_final for r in rs], 0)],
                "seeds": len(rs),
            }
        )
    reference = next((r for r in runs if r["strategy"] == "amf"), None)
    if reference is not None:
        ref = np.asarray(reference["auc_per_seed"])
        for run in runs:
            if run is reference:
                continue
            diff = ref - np.asarray(run["auc_per_seed"])  # same seeds, same pre-trained pi_0
            mean, low, high = _mean_ci(diff[:, None])
            run["amf_auc_minus_this"] = {
                "mean": float(mean[0]),
                "ci": [float(low[0]), float(high[0])],
                "amf_better_seeds": int(np.sum(diff > 0)),
                "ties": int(np.sum(diff == 0)),
            }
    return runs


def format_table(runs: Sequence[dict[str, Any]], hard: np.ndarray) -> str:
    """Format a Markdown table: AUC with its band, initial and final success, hard-task picks."""
    from tabulate import tabulate

    headers = ["strategy", "prior", "AUC", "95% CI", "initial", "final", "hard picks", "seeds"]
    headers.append("amf - this (paired 95% CI)")
    rows = []
    for run in runs:
        picks = np.asarray(run["picks_per_task"])
        share = picks[hard].sum() / max(picks.sum(), 1)
        lo, hi = run["auc_ci"]
        rows.append(
            [
                run["strategy"],
                "yes" if run["adaptive_prior"] else "no",
                f"{run['auc']:.3f}",
                f"[{lo:.3f}, {hi:.3f}]",
                f"{run['initial']:.3f}",
                f"{run['curve'][-1]:.3f}",
                f"{share:.0%}",
                str(run["seeds"]),
                _paired_text(run),
            ]
        )
    return tabulate(rows, headers=headers, tablefmt="github", disable_numparse=True)


def _paired_text(run: dict[str, Any]) -> str:
    paired = run.get("amf_auc_minus_this")
    if paired is None:
        return ""
    lo, hi = paired["ci"]
    return f"{paired['mean']:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def throughput(worker: Worker, results: Sequence[RunResult]) -> dict[str, Any]:
    """Env steps/s, embedding rows/s and the share of selector transport vs compute."""
    sec, cnt = worker.timer.seconds, worker.timer.counts
    rounds = max(1.0, cnt.get("selector round trip", 0.0))

    def rate(name: str) -> float:
        return cnt.get(name, 0.0) / sec[name] if sec.get(name) else math.nan

    def per_call(*names: str) -> float:
        calls = sum(worker.timer.calls.get(n, 0) for n in names)
        return sum(sec.get(n, 0.0) for n in names) / calls if calls else 0.0

    # Mean seconds of each stage of a round, steady state (first calls, which compile, apart).
    per_round = {
        "policy rollouts": per_call("policy rollouts"),
        "embeddings": per_call("embeddings"),
        "log-likelihoods": per_call("log-likelihoods"),
        "selector call": per_call("selector call"),
        "fine-tuning": per_call(*[k for k in sec if k.startswith("fine-tuning")]),
    }
    total = sum(per_round.values())
    round_trip = sec.get("selector round trip", 0.0)
    compute = sec.get("selector compute", 0.0)
    call = sec.get("selector call", 0.0)
    return {
        "policy_env_steps_per_s": rate("policy rollouts"),
        "expert_env_steps_per_s": rate("expert rollouts"),
        "embedding_rows_per_s": rate("embeddings"),
        "loglik_policy_evals_per_s": rate("log-likelihoods"),
        "seconds_per_round": per_round,
        "round_seconds": total,
        "selector_compute_share_of_round": compute / rounds / total if total else math.nan,
        "selector_transport_share_of_round": (call - compute) / rounds / total
        if total
        else math.nan,
        "selector_call_ms": 1e3 * call / rounds,
        "selector_request_mb": cnt.get("selector call", 0.0) / rounds / 1e6,
        "selector_round_trip_ms": 1e3 * round_trip / rounds,
        "selector_compute_ms": 1e3 * compute / rounds,
        "selector_decode_encode_ms": 1e3 * sec.get("selector decode+encode", 0.0) / rounds,
        "share_of_round": {k: v / total for k, v in per_round.items()} if total else {},
        "stage_seconds_total": dict(sec),
        "first_call_seconds": dict(worker.timer.first),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
    }


def format_throughput(tp: dict[str, Any]) -> str:
    """Format the throughput figures as text lines."""
    per = tp["seconds_per_round"]
    split = ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in per.items())
    call, rt = tp["selector_call_ms"], tp["selector_round_trip_ms"]
    compute_share = tp["selector_compute_share_of_round"]
    transport_share = tp["selector_transport_share_of_round"]
    return "\n".join(
        [
            f"worker env-steps/s: policy {tp['policy_env_steps_per_s']:,.0f}, expert "
            f"{tp['expert_env_steps_per_s']:,.0f} (MJX on {tp['jax_backend']})",
            f"embedding rows/s: {tp['embedding_rows_per_s']:,.0f}",
            f"per round: {split} (total {1e3 * tp['round_seconds']:.1f} ms)",
            f"selector call {call:.2f} ms for {tp['selector_request_mb']:.2f} MB = copy into "
            f"shared memory {call - rt:.2f} ms + round trip {rt:.2f} ms (selector compute "
            f"{tp['selector_compute_ms']:.2f} ms, decode+encode "
            f"{tp['selector_decode_encode_ms']:.2f} ms)",
            f"share of a round: selector compute {compute_share:.1%}, transport (copy, notify, "
            f"decode, encode) {transport_share:.1%}, worker (rollouts, embeddings, likelihoods, "
            f"fine-tuning) {1 - compute_share - transport_share:.1%}",
        ]
    )


def plot_success(runs: Sequence[dict[str, Any]], path: Path, title: str) -> bool:
    """Mean success per round with 95% bands; False (and no file) without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for run in runs:
        rounds = np.arange(len(run["curve"]) + 1)
        mean = np.array([run["initial"], *run["curve"]])
        low = np.array([run["initial"], *run["curve_ci_low"]])
        high = np.array([run["initial"], *run["curve_ci_high"]])
        style = "-" if run["adaptive_prior"] else "--"
        (line,) = ax.plot(rounds, mean, style, label=f"{run['strategy']} (AUC {run['auc']:.3f})")
        ax.fill_between(rounds, low, high, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("round (demonstrations requested)")
    ax.set_ylabel("mean success over all tasks")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _parser() -> argparse.ArgumentParser:
    defaults = ExperimentConfig()
    p = argparse.ArgumentParser(
        prog="python -m amf_selector.demo.mjx",
        description="Active multi-task fine-tuning of a JAX MLP policy in MJX against the "
        "real amf-selector; writes DIR/results.json and DIR/success.png.",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--seeds", type=int, default=defaults.seeds, help="repetitions")
    p.add_argument("--rounds", type=int, default=defaults.rounds, help="fine-tuning rounds")
    p.add_argument("--batch-size", type=int, default=defaults.batch_size, help="demos per round")
    p.add_argument(
        "--strategies",
        default=",".join(defaults.strategies),
        help=f"comma-separated, from {','.join(STRATEGIES)}",
    )
    p.add_argument("--tasks", type=int, default=defaults.env.n_tasks, help="number of tasks")
    p.add_argument("--instance", help="use a running selector of this instance")
    p.add_argument("--selector-bin", type=Path, help="selector binary to start")
    p.add_argument("--noise-var", type=float, default=defaults.noise_var, help="rho^2")
    p.add_argument(
        "--label", default=defaults.label, choices=["expected", "sampled"], help="embedding label"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    args = _parser().parse_args(argv)
    config = ExperimentConfig(
        env=replace(ReachConfig(), n_tasks=args.tasks),
        strategies=tuple(s.strip() for s in args.strategies.split(",") if s.strip()),
        seeds=args.seeds,
        rounds=args.rounds,
        batch_size=args.batch_size,
        noise_var=args.noise_var,
        label=args.label,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    say = (lambda _m: None) if args.quiet else partial(print, flush=True)
    start = time.perf_counter()
    say(
        f"MJX point-mass reaching: {config.env.n_tasks} tasks (odd = hard), pre-trained on "
        f"{list(config.pretrained)}, {config.seeds} seeds x {config.rounds} rounds x "
        f"{config.batch_size} demos, strategies {', '.join(config.strategies)}"
    )
    if args.instance:
        results, worker = run_experiment(config, args.instance, progress=say)
    else:
        with selector_process(args.selector_bin) as instance:
            results, worker = run_experiment(config, instance, progress=say)
    runs = summarize(results, config.strategies)
    tp = throughput(worker, results)
    elapsed = time.perf_counter() - start
    record = {
        "runs": runs,
        "config": _jsonable(asdict(config)),
        "hard_tasks": [int(i) for i in np.flatnonzero(worker.env.hard)],
        "pretrained_tasks": list(config.pretrained),
        "throughput": _jsonable(tp),
        "elapsed_seconds": elapsed,
        "per_seed": [_jsonable(asdict(r)) for r in results],
    }
    (args.out / "results.json").write_text(json.dumps(record, indent=2) + "\n")
    plotted = plot_success(
        runs,
        args.out / "success.png",
        f"MJX reaching, {config.env.n_tasks} tasks, pre-trained on half ({config.seeds} seeds)",
    )
    print(format_table(runs, worker.env.hard))
    print(format_throughput(tp))
    print(
        f"wrote {args.out / 'results.json'}"
        + (f" and {args.out / 'success.png'}" if plotted else " (no matplotlib: no plot)")
        + f" in {elapsed:.1f} s"
    )
    return 0


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


if __name__ == "__main__":
    exit_on_sigterm()  # children (selector, workers) stop with this process
    sys.exit(main())
