"""An independent brute-force reference of the ``rank`` semantics of DESIGN.md section 3.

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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
) -> ReferenceResult:
    """Answer a ``rank`` request by brute force (keyword arguments as ``Client.rank``)."""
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
    kappa = float(np.mean(np.einsum("ij,ij->i", x_targets, x_targets))) if normalize else 1.0
    gp = _GP(sigma2 / kappa, rho2)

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
                # Not defined by DESIGN.md (0/0); the selector averages the blocks equally.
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
