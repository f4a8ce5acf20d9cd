"""An independent brute-force reference of the semantics of docs/design.md#semantics-of-rank.

Dense float64 linear algebra in function space: explicit kernel matrices, posterior variances by
``numpy.linalg.solve``, one full recomputation per block and per greedy step. Slow and simple on
purpose; it is written from the design text alone (not from the Rust engine) so that agreement
means something.

* Kernel ``k(x, x') = prior_var * <x, x'> / kappa``; ``kappa`` = mean squared norm of the target
  rows when ``normalize`` (default), else 1. Defaults: ``prior_var`` 1, ``noise_var`` 0.1.
* ``v_a`` = posterior variance of target ``a`` given the conditioning rows observed with noise
  ``noise_var``; ``v_a|b`` the same after also observing the rows of block ``b``.
* ``amf``: ``gain_b = sum_a w_a * 0.5 * ln((v_a + rho2) / (v_a|b + rho2))``; ``vtl``:
  ``sum_a w_a (v_a - v_a|b)``; ``uncertainty``: mean posterior variance of the block's own rows.
  ``score(c) = sum_b w_b gain_b / sum_b w_b`` over the blocks of ``c``.
* ``uniform``: picks are SplitMix64(seed) draws, index ``(next * n_ranked) >> 64`` into the
  ranked tasks sorted ascending; scores 0. ``rebalance``: ``score = -count``; each pick takes the
  lowest count (ties: smaller id) and increments it.
* Ranking by score descending, ties to the smaller id (scores of the first step). Greedy picks:
  after each pick, the rows of the picked task's highest-weight block (ties: the first) join the
  conditioning and every score is recomputed.

Pool and GP requests (``reference_pool``, ``reference_gp``), from docs/design.md#pool-request
and docs/design.md#gp-request alone:

* ``log w_i(c) = tau * (traj_loglik[i, c] - traj_loglik[i, traj_task[i]])``, ``w(c)`` = softmax
  over the trajectories i (log-sum-exp in float64); ESS ``1 / sum_i w_i(c)**2``.
* Targets: every pair (c, s) with ``omega = mu(c) * w_traj(s)(c) / L_traj(s)``, task c. Blocks of
  task c': every trajectory j re-paired with c', weight ``w_j(c')``; with ``max_proxies = k > 0``
  the k heaviest (ties: smaller j), renormalised. Conditioning: absent = every pool state paired
  with its own trajectory's task; present (possibly empty) = as given.
* Pool: rows are ``pool_embeddings[c, s]``, then the generic reference above. GP: a dense
  function-space GP on the pairs with the explicit product kernel
  ``prior_var * k(|s - s'| / l_s) * k(|f_c - f_c'| / l_c)`` (no normalisation), never features.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MASK64 = (1 << 64) - 1
GOLDEN_GAMMA = 0x9E3779B97F4A7C15
DEFAULT_PRIOR_VAR = 1.0
DEFAULT_NOISE_VAR = 0.1
GP_OBJECTIVES = ("amf", "vtl", "uncertainty")
OBJECTIVES = (*GP_OBJECTIVES, "uniform", "rebalance")


class SplitMix64:
    """The SplitMix64 generator (Steele, Lea, Flood 2014), all arithmetic mod 2**64."""

    def __init__(self, seed: int) -> None:
        self.state = seed & MASK64

    def next(self) -> int:
        """Return the next 64-bit output."""
        self.state = (self.state + GOLDEN_GAMMA) & MASK64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
        return z ^ (z >> 31)

    def below(self, n: int) -> int:
        """Return a draw in ``[0, n)`` by the multiply-shift rule ``(next * n) >> 64``."""
        return (self.next() * n) >> 64


@dataclass
class ReferenceResult:
    """What the reference answers, plus how far it was from a tie."""

    tasks: np.ndarray
    scores: np.ndarray
    picks: list[int]
    mean_posterior_variance: np.ndarray
    n_targets: np.ndarray
    # Relative gap between adjacent ranked scores (min over pairs; inf if < 2 tasks).
    rank_gap: float = math.inf
    # Relative gap between the best and second-best score at each greedy step.
    pick_gaps: list[float] = field(default_factory=list)
    # Score vector (by task id, NaN for unranked) at each greedy step.
    step_scores: list[np.ndarray] = field(default_factory=list)
    # Pool and GP requests: 1 / sum_i w_i(c)**2 per task (None for generic requests).
    effective_sample_size: np.ndarray | None = None

    @property
    def ranking(self) -> list[tuple[int, float]]:
        """``[(task, score), ...]`` best first."""
        return [(int(t), float(s)) for t, s in zip(self.tasks, self.scores, strict=True)]


def _f64(array: object, dtype: type = np.float32) -> np.ndarray:
    """Round to the wire dtype first (the selector sees f32), then compute in float64."""
    return np.asarray(np.asarray(array, dtype=dtype), dtype=np.float64)


def _rel_gap(a: float, b: float) -> float:
    scale = max(abs(a), abs(b))
    if scale == 0.0:
        return 0.0 if a == b else math.inf
    return abs(a - b) / scale


class _GP:
    """Function-space GP with a linear kernel scaled by ``prior_var / kappa``."""

    def __init__(self, scale: float, noise_var: float) -> None:
        self.scale = scale
        self.noise_var = noise_var

    def kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self.scale * (a @ b.T)

    def posterior_variance(self, query: np.ndarray, observed: np.ndarray) -> np.ndarray:
        """Latent posterior variance at ``query`` rows after noisy observations at ``observed``."""
        prior = self.scale * np.einsum("ij,ij->i", query, query)
        if observed.shape[0] == 0:
            return prior
        gram = self.kernel(observed, observed) + self.noise_var * np.eye(observed.shape[0])
        cross = self.kernel(observed, query)  # (n_obs, m)
        solved = np.linalg.solve(gram, cross)
        return prior - np.einsum("ij,ij->j", cross, solved)


def reference_rank(
    *,
    targets: object,
    candidates: object,
    candidate_block: object,
    block_task: object,
    conditioning: object = None,
    target_weights: object = None,
    target_tasks: object = None,
    block_weight: object = None,
    task_counts: object = None,
    objective: str = "amf",
    noise_var: float | None = None,
    prior_var: float | None = None,
    normalize: bool = True,
    batch_size: int = 1,
    seed: int = 0,
    n_tasks: int | None = None,
    kappa: float | None = None,
) -> ReferenceResult:
    """Answer a ``rank`` request by brute force (keyword arguments as ``Client.rank``).

    ``kappa``, when given, is the kernel normaliser itself (as a session fixes it at open),
    whatever ``normalize`` says.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}")
    x_targets = _f64(targets)
    x_cand = _f64(candidates)
    d = x_targets.shape[1]
    x_cond = np.zeros((0, d)) if conditioning is None else _f64(conditioning).reshape(-1, d)
    cand_block = np.asarray(candidate_block, dtype=np.int64)
    blk_task = np.asarray(block_task, dtype=np.int64)
    n_blocks = blk_task.shape[0]
    blk_weight = np.ones(n_blocks) if block_weight is None else _f64(block_weight)
    n_target_rows = x_targets.shape[0]
    omega = np.ones(n_target_rows) if target_weights is None else _f64(target_weights)
    omega = omega / omega.sum()
    if n_tasks is None:
        if task_counts is not None:
            n_tasks = len(task_counts)  # type: ignore[arg-type]
        else:
            ids = [blk_task.max(initial=-1)]
            if target_tasks is not None:
                ids.append(np.asarray(target_tasks, dtype=np.int64).max(initial=-1))
            n_tasks = int(max(ids)) + 1
    rho2 = DEFAULT_NOISE_VAR if noise_var is None else float(noise_var)
    sigma2 = DEFAULT_PRIOR_VAR if prior_var is None else float(prior_var)
    if kappa is None:
        kappa = float(np.mean(np.einsum("ij,ij->i", x_targets, x_targets))) if normalize else 1.0
    gp = _GP(sigma2 / kappa, rho2)

    return _rank_core(
        gp,
        x_targets=x_targets,
        x_cand=x_cand,
        x_cond=x_cond,
        cand_block=cand_block,
        blk_task=blk_task,
        blk_weight=blk_weight,
        omega=omega,
        target_tasks=target_tasks,
        task_counts=task_counts,
        objective=objective,
        rho2=rho2,
        batch_size=batch_size,
        seed=seed,
        n_tasks=n_tasks,
    )


def _rank_core(
    gp: Any,
    *,
    x_targets: np.ndarray,
    x_cand: np.ndarray,
    x_cond: np.ndarray,
    cand_block: np.ndarray,
    blk_task: np.ndarray,
    blk_weight: np.ndarray,
    omega: np.ndarray,
    target_tasks: object,
    task_counts: object,
    objective: str,
    rho2: float,
    batch_size: int,
    seed: int,
    n_tasks: int,
) -> ReferenceResult:
    """Rank with any GP that has ``posterior_variance(query_rows, observed_rows)``.

    ``omega`` is normalised; rows are whatever the GP's kernel reads (embeddings, pairs).
    """
    n_blocks = blk_task.shape[0]
    block_rows = [x_cand[cand_block == b] for b in range(n_blocks)]
    ranked = sorted({int(t) for t in blk_task})
    blocks_of = {c: [b for b in range(n_blocks) if blk_task[b] == c] for c in ranked}

    # Diagnostics: posterior variance of the targets given the conditioning, before any pick.
    v0 = gp.posterior_variance(x_targets, x_cond)
    mean_var = np.full(n_tasks, np.nan)
    n_targets = np.zeros(n_tasks, dtype=np.int64)
    if target_tasks is not None:
        tt = np.asarray(target_tasks, dtype=np.int64)
        for c in range(n_tasks):
            rows = tt == c
            n_targets[c] = int(rows.sum())
            if n_targets[c]:
                mean_var[c] = float(v0[rows].mean())

    def task_scores(observed: np.ndarray) -> np.ndarray:
        scores = np.full(n_tasks, np.nan)
        v_d = gp.posterior_variance(x_targets, observed)
        gains = np.empty(n_blocks)
        for b in range(n_blocks):
            if objective == "uncertainty":
                gains[b] = float(gp.posterior_variance(block_rows[b], observed).mean())
                continue
            v_db = gp.posterior_variance(x_targets, np.vstack([observed, block_rows[b]]))
            if objective == "amf":
                gains[b] = float(np.sum(omega * 0.5 * np.log((v_d + rho2) / (v_db + rho2))))
            else:
                gains[b] = float(np.sum(omega * (v_d - v_db)))
        for c in ranked:
            bs = blocks_of[c]
            w = blk_weight[bs]
            if np.sum(w) == 0:
                # 0/0: docs/design.md#semantics-of-rank takes the plain mean of the blocks.
                w = np.ones(len(bs))
            scores[c] = float(np.sum(w * gains[bs]) / np.sum(w))
        return scores

    def order(scores: np.ndarray) -> list[int]:
        return sorted(ranked, key=lambda c: (-scores[c], c))

    def gaps(scores: np.ndarray, ordered: list[int]) -> list[float]:
        return [_rel_gap(scores[a], scores[b]) for a, b in zip(ordered, ordered[1:], strict=False)]

    picks: list[int] = []
    pick_gaps: list[float] = []
    step_scores: list[np.ndarray] = []
    if objective in GP_OBJECTIVES:
        observed = x_cond
        first = task_scores(observed)
        scores = first
        for step in range(batch_size):
            if step:
                scores = task_scores(observed)
            step_scores.append(scores)
            ordered = order(scores)
            best = ordered[0]
            picks.append(best)
            pick_gaps.append(gaps(scores, ordered)[0] if len(ordered) > 1 else math.inf)
            bs = blocks_of[best]
            chosen = bs[int(np.argmax(blk_weight[bs]))]  # argmax returns the first maximum
            observed = np.vstack([observed, block_rows[chosen]])
    elif objective == "uniform":
        first = np.full(n_tasks, np.nan)
        first[ranked] = 0.0
        rng = SplitMix64(seed)
        picks = [ranked[rng.below(len(ranked))] for _ in range(batch_size)]
        pick_gaps = [math.inf] * batch_size
    else:  # rebalance
        counts = np.zeros(n_tasks, dtype=np.int64)
        if task_counts is not None:
            counts[:] = np.asarray(task_counts, dtype=np.int64)
        first = np.full(n_tasks, np.nan)
        first[ranked] = -counts[ranked].astype(np.float64)
        for _ in range(batch_size):
            best = min(ranked, key=lambda c: (counts[c], c))
            picks.append(best)
            counts[best] += 1
        pick_gaps = [math.inf] * batch_size

    ordered = order(first)
    rank_gaps = gaps(first, ordered) if objective in GP_OBJECTIVES else []
    return ReferenceResult(
        tasks=np.array(ordered, dtype=np.int64),
        scores=np.array([first[c] for c in ordered], dtype=np.float64),
        picks=picks,
        mean_posterior_variance=mean_var,
        n_targets=n_targets,
        rank_gap=min(rank_gaps, default=math.inf),
        pick_gaps=pick_gaps,
        step_scores=step_scores,
    )


# ---------------------------------------------------------------------------------------------
# Pool and GP requests


def reference_importance_weights(
    traj_loglik: object, traj_task: object, temperature: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``w`` of shape (T, M) (``w[c, i] = w_i(c)``) and the ESS of each task."""
    loglik = _f64(traj_loglik)  # (M, T)
    own_task = np.asarray(traj_task, dtype=np.int64)
    n_traj = loglik.shape[0]
    own = loglik[np.arange(n_traj), own_task]
    log_w = (temperature * (loglik - own[:, None])).T  # (T, M)
    log_w = log_w - log_w.max(axis=1, keepdims=True)
    w = np.exp(log_w)
    w /= w.sum(axis=1, keepdims=True)
    return w, 1.0 / np.sum(w * w, axis=1)


@dataclass
class _PoolReduction:
    """The generic request a pool reduces to, as (task, state) pair indices."""

    weights: np.ndarray  # (T, M)
    ess: np.ndarray  # (T,)
    states_of: list[np.ndarray]  # pool states of each trajectory
    omega: np.ndarray  # (T * S,), target (c, s) at c * S + s
    target_tasks: np.ndarray  # (T * S,)
    blocks: list[tuple[int, int, float]]  # (task, trajectory, weight)
    default_pairs: list[tuple[int, int]]  # (task, state) of the default conditioning


def _reduce_pool(
    *,
    n_tasks: int,
    pool_traj: object,
    traj_task: object,
    traj_loglik: object,
    task_weights: object,
    temperature: float,
    max_proxies: int,
) -> _PoolReduction:
    traj = np.asarray(pool_traj, dtype=np.int64)
    own = np.asarray(traj_task, dtype=np.int64)
    n_traj = own.shape[0]
    n_states = traj.shape[0]
    w, ess = reference_importance_weights(traj_loglik, own, temperature)
    mu = np.full(n_tasks, 1.0 / n_tasks) if task_weights is None else _f64(task_weights)
    mu = mu / mu.sum()
    states_of = [np.flatnonzero(traj == i) for i in range(n_traj)]
    lengths = np.array([len(s) for s in states_of], dtype=np.float64)
    omega = np.concatenate([mu[c] * w[c, traj] / lengths[traj] for c in range(n_tasks)])
    target_tasks = np.repeat(np.arange(n_tasks), n_states)
    blocks = []
    for c in range(n_tasks):
        order = sorted(range(n_traj), key=lambda j: (-w[c, j], j))
        kept = sorted(order[:max_proxies] if max_proxies else order)
        total = sum(w[c, j] for j in kept)
        blocks.extend((c, j, float(w[c, j] / total)) for j in kept)
    default_pairs = [(int(own[traj[s]]), s) for s in range(n_states)]
    return _PoolReduction(w, ess, states_of, omega, target_tasks, blocks, default_pairs)


def reference_pool(
    *,
    pool_embeddings: object,
    pool_traj: object,
    traj_task: object,
    traj_loglik: object,
    task_weights: object = None,
    conditioning: object = None,
    task_counts: object = None,
    objective: str = "amf",
    noise_var: float | None = None,
    prior_var: float | None = None,
    normalize: bool = True,
    batch_size: int = 1,
    seed: int = 0,
    temperature: float = 1.0,
    max_proxies: int = 0,
) -> ReferenceResult:
    """Answer a pool request by brute force (keyword arguments as ``Client.rank_pool``)."""
    emb = _f64(pool_embeddings)
    n_tasks, n_states, d = emb.shape
    red = _reduce_pool(
        n_tasks=n_tasks,
        pool_traj=pool_traj,
        traj_task=traj_task,
        traj_loglik=traj_loglik,
        task_weights=task_weights,
        temperature=temperature,
        max_proxies=max_proxies,
    )
    candidates = np.vstack([emb[c, red.states_of[j]] for c, j, _ in red.blocks])
    sizes = [len(red.states_of[j]) for _, j, _ in red.blocks]
    if conditioning is None:
        x_cond = np.array([emb[c, s] for c, s in red.default_pairs]).reshape(-1, d)
    else:
        x_cond = _f64(conditioning).reshape(-1, d)
    result = reference_rank(
        targets=emb.reshape(n_tasks * n_states, d),
        target_weights=red.omega,
        target_tasks=red.target_tasks,
        candidates=candidates,
        candidate_block=np.repeat(np.arange(len(red.blocks)), sizes),
        block_task=np.array([c for c, _, _ in red.blocks]),
        block_weight=np.array([w for _, _, w in red.blocks]),
        conditioning=x_cond,
        task_counts=task_counts,
        objective=objective,
        noise_var=noise_var,
        prior_var=prior_var,
        normalize=normalize,
        batch_size=batch_size,
        seed=seed,
        n_tasks=n_tasks,
    )
    result.effective_sample_size = red.ess
    return result


def _profile(kernel: str, r: np.ndarray) -> np.ndarray:
    if kernel == "rbf":
        return np.exp(-0.5 * r * r)
    if kernel == "matern52":
        a = math.sqrt(5.0) * r
        return (1.0 + a + a * a / 3.0) * np.exp(-a)
    raise ValueError(f"unknown kernel {kernel!r}")


def _distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1))


class _ProductKernelGP:
    """Function-space GP on pair rows ``[state (d_s), task features (d_c)]``."""

    def __init__(
        self, d_s: int, kernel: str, l_s: float, l_c: float, prior_var: float, noise_var: float
    ) -> None:
        self.d_s, self.kernel_name, self.l_s, self.l_c = d_s, kernel, l_s, l_c
        self.prior_var = prior_var
        self.noise_var = noise_var

    def kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d_s = self.d_s
        k_s = _profile(self.kernel_name, _distances(a[:, :d_s], b[:, :d_s]) / self.l_s)
        k_c = _profile(self.kernel_name, _distances(a[:, d_s:], b[:, d_s:]) / self.l_c)
        return self.prior_var * k_s * k_c

    def posterior_variance(self, query: np.ndarray, observed: np.ndarray) -> np.ndarray:
        prior = np.full(query.shape[0], self.prior_var)
        if observed.shape[0] == 0:
            return prior
        gram = self.kernel(observed, observed) + self.noise_var * np.eye(observed.shape[0])
        cross = self.kernel(observed, query)
        return prior - np.einsum("ij,ij->j", cross, np.linalg.solve(gram, cross))


def reference_gp(
    *,
    pool_states: object,
    task_features: object,
    pool_traj: object,
    traj_task: object,
    traj_loglik: object,
    task_weights: object = None,
    conditioning_states: object = None,
    conditioning_tasks: object = None,
    task_counts: object = None,
    kernel: str = "rbf",
    state_lengthscale: float = 1.0,
    task_lengthscale: float = 0.6,
    objective: str = "amf",
    noise_var: float | None = None,
    prior_var: float | None = None,
    batch_size: int = 1,
    seed: int = 0,
    temperature: float = 1.0,
    max_proxies: int = 0,
) -> ReferenceResult:
    """Answer a GP request by brute force (keyword arguments as ``Client.rank_gp``)."""
    states = _f64(pool_states)
    feats = _f64(task_features)
    n_states, d_s = states.shape
    n_tasks = feats.shape[0]
    red = _reduce_pool(
        n_tasks=n_tasks,
        pool_traj=pool_traj,
        traj_task=traj_task,
        traj_loglik=traj_loglik,
        task_weights=task_weights,
        temperature=temperature,
        max_proxies=max_proxies,
    )

    def pairs(tasks: object, rows: np.ndarray) -> np.ndarray:
        tasks = np.asarray(tasks, dtype=np.int64).reshape(-1)
        return np.hstack([rows.reshape(len(tasks), d_s), feats[tasks]])

    x_targets = pairs(np.repeat(np.arange(n_tasks), n_states), np.tile(states, (n_tasks, 1)))
    x_cand = np.vstack(
        [
            pairs(np.full(len(red.states_of[j]), c), states[red.states_of[j]])
            for c, j, _ in red.blocks
        ]
    )
    sizes = [len(red.states_of[j]) for _, j, _ in red.blocks]
    if conditioning_states is None:
        x_cond = pairs([c for c, _ in red.default_pairs], states[[s for _, s in red.default_pairs]])
    else:
        x_cond = pairs(conditioning_tasks, _f64(conditioning_states).reshape(-1, d_s))
    rho2 = DEFAULT_NOISE_VAR if noise_var is None else float(noise_var)
    sigma2 = DEFAULT_PRIOR_VAR if prior_var is None else float(prior_var)
    gp = _ProductKernelGP(d_s, kernel, state_lengthscale, task_lengthscale, sigma2, rho2)
    result = _rank_core(
        gp,
        x_targets=x_targets,
        x_cand=x_cand,
        x_cond=x_cond,
        cand_block=np.repeat(np.arange(len(red.blocks)), sizes),
        blk_task=np.array([c for c, _, _ in red.blocks], dtype=np.int64),
        blk_weight=np.array([w for _, _, w in red.blocks]),
        omega=red.omega / red.omega.sum(),
        target_tasks=red.target_tasks,
        task_counts=task_counts,
        objective=objective,
        rho2=rho2,
        batch_size=batch_size,
        seed=seed,
        n_tasks=n_tasks,
    )
    result.effective_sample_size = red.ess
    return result
