"""A small dense numpy implementation of the selector's GP request, for checking the demo.

It follows docs/design.md#pool-request and docs/design.md#gp-request literally: self-normalised
importance weights from ``traj_loglik``, target rows ``(state, task)`` weighted
``mu(c) * w_traj(c) / L_traj``, one block per pool trajectory re-paired with each candidate task,
the product RBF kernel, exact posterior variances, greedy batches. It exists so that the demo can
run (``--backend numpy``) and be compared where no selector binary is at hand; the demo's default
and its results use the real selector over shared memory.

Two shortcuts, both numerically invisible here: target rows whose weight is below
``1e-12`` of the largest weight are dropped, and the posterior is recomputed from scratch after
each greedy pick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ReferenceRanking", "reference_rank_gp"]

_MASK64 = (1 << 64) - 1
_GOLDEN_GAMMA = 0x9E3779B97F4A7C15
_TARGET_FLOOR = 1e-12


@dataclass(frozen=True)
class ReferenceRanking:
    """The answer of :func:`reference_rank_gp` (the fields the demo reads of a ``Ranking``).

    Attributes
    ----------
    tasks : numpy.ndarray of int64
        Ranked tasks, best first.
    scores : numpy.ndarray of float64
        Their scores at the first greedy step.
    picks : numpy.ndarray of uint32
        The batch to demonstrate.
    effective_sample_size : numpy.ndarray of float64, shape (T,)
        ``1 / sum_i w_i(c)^2`` of each task's importance weights.
    """

    tasks: np.ndarray
    scores: np.ndarray
    picks: np.ndarray
    effective_sample_size: np.ndarray


def _splitmix_draws(seed: int, n: int, count: int) -> list[int]:
    """``count`` draws in ``[0, n)`` by SplitMix64 and the multiply-shift rule."""
    state = seed & _MASK64
    out = []
    for _ in range(count):
        state = (state + _GOLDEN_GAMMA) & _MASK64
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        z ^= z >> 31
        out.append((z * n) >> 64)
    return out


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d, 0.0)


def reference_rank_gp(
    *,
    pool_states: np.ndarray,
    task_features: np.ndarray,
    pool_traj: np.ndarray,
    traj_task: np.ndarray,
    traj_loglik: np.ndarray,
    task_weights: np.ndarray | None = None,
    conditioning_states: np.ndarray | None = None,
    conditioning_tasks: np.ndarray | None = None,
    task_counts: np.ndarray | None = None,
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
) -> ReferenceRanking:
    """Answer a GP request by dense linear algebra (arguments as ``Client.rank_gp``).

    Returns
    -------
    ReferenceRanking
        Ranked tasks, first-step scores, picks and effective sample sizes.
    """
    if kernel != "rbf":
        raise ValueError(f"the reference implements kernel 'rbf' only, not {kernel!r}")
    if objective not in ("amf", "vtl", "uniform", "rebalance"):
        raise ValueError(f"unknown objective {objective!r}")
    rho2 = 0.1 if noise_var is None else float(noise_var)
    sigma2 = 1.0 if prior_var is None else float(prior_var)
    # Round to the wire dtypes first: the selector sees float32.
    states = np.asarray(pool_states, np.float32).astype(np.float64)
    feats = np.asarray(task_features, np.float32).astype(np.float64)
    traj_of = np.asarray(pool_traj, np.int64)
    own_task = np.asarray(traj_task, np.int64)
    loglik = np.asarray(traj_loglik, np.float32).astype(np.float64)
    n_traj, n_tasks = loglik.shape
    mu = np.ones(n_tasks) if task_weights is None else np.asarray(task_weights, np.float64)
    mu = mu / mu.sum()

    log_w = temperature * (loglik - loglik[np.arange(n_traj), own_task][:, None])
    log_w -= log_w.max(axis=0, keepdims=True)
    w = np.exp(log_w)
    w /= w.sum(axis=0, keepdims=True)  # (M, T): column c = weights of the trajectories for c
    ess = 1.0 / np.sum(w * w, axis=0)

    task_kernel = np.exp(-_sqdist(feats, feats) / (2.0 * task_lengthscale**2))

    def k(sa: np.ndarray, ta: np.ndarray, sb: np.ndarray, tb: np.ndarray) -> np.ndarray:
        ks = np.exp(-_sqdist(sa, sb) / (2.0 * state_lengthscale**2))
        return sigma2 * ks * task_kernel[np.ix_(ta, tb)]

    lengths = np.bincount(traj_of, minlength=n_traj).astype(np.float64)
    omega = mu[None, :] * w[traj_of, :] / lengths[traj_of][:, None]  # (S, T)
    keep = omega > _TARGET_FLOOR * omega.max()
    t_state, t_task = np.nonzero(keep)
    x_t, c_t, om = states[t_state], t_task, omega[t_state, t_task]
    om = om / om.sum()

    # Blocks: each candidate task c re-pairs the top trajectories by w(c) with c.
    blocks: list[tuple[int, np.ndarray, float]] = []  # (task, state rows, weight)
    for c in range(n_tasks):
        order = np.argsort(-w[:, c], kind="stable")
        if max_proxies > 0:
            order = order[:max_proxies]
        total = w[order, c].sum()
        for j in order:
            blocks.append((c, np.nonzero(traj_of == j)[0], float(w[j, c] / total)))

    if conditioning_states is None:
        cond_s, cond_t = states, own_task[traj_of]
    else:
        cond_s = np.asarray(conditioning_states, np.float32).astype(np.float64)
        cond_t = np.asarray(conditioning_tasks, np.int64)
    cond_s = cond_s.reshape(-1, states.shape[1])

    def scores_given(obs_s: np.ndarray, obs_t: np.ndarray) -> np.ndarray:
        n_obs = obs_s.shape[0]
        b_rows = [states[rows] for _, rows, _ in blocks]
        b_task = [np.full(len(rows), c) for c, rows, _ in blocks]
        all_b = np.concatenate(b_rows)
        all_bt = np.concatenate(b_task)
        prior_t = np.full(len(om), sigma2)
        if n_obs:
            chol = np.linalg.cholesky(k(obs_s, obs_t, obs_s, obs_t) + rho2 * np.eye(n_obs))
            a = np.linalg.solve(chol, k(obs_s, obs_t, x_t, c_t))
            cb = np.linalg.solve(chol, k(obs_s, obs_t, all_b, all_bt))
        else:
            a = np.zeros((0, len(om)))
            cb = np.zeros((0, len(all_b)))
        v_d = prior_t - np.sum(a * a, axis=0)
        cross = k(x_t, c_t, all_b, all_bt) - a.T @ cb  # (N, R) posterior covariances
        gains = np.empty(len(blocks))
        start = 0
        for i, rows in enumerate(b_rows):
            sl = slice(start, start + len(rows))
            start += len(rows)
            cov = k(b_rows[i], b_task[i], b_rows[i], b_task[i]) - cb[:, sl].T @ cb[:, sl]
            p = cross[:, sl]
            v_db = v_d - np.sum(p * np.linalg.solve(cov + rho2 * np.eye(len(rows)), p.T).T, 1)
            if objective == "amf":
                gains[i] = np.sum(om * 0.5 * np.log((v_d + rho2) / (v_db + rho2)))
            else:
                gains[i] = np.sum(om * (v_d - v_db))
        scores = np.zeros(n_tasks)
        for i, (c, _, weight) in enumerate(blocks):
            scores[c] += weight * gains[i]
        return scores

    tasks_all = np.arange(n_tasks)
    picks: list[int] = []
    if objective in ("amf", "vtl"):
        obs_s, obs_t = cond_s, cond_t
        first = None
        for _ in range(batch_size):
            scores = scores_given(obs_s, obs_t)
            if first is None:
                first = scores
            best = int(min(tasks_all, key=lambda c: (-scores[c], c)))
            picks.append(best)
            block = max(
                (b for b in blocks if b[0] == best), key=lambda b: b[2]
            )  # max keeps the first of equal weights
            obs_s = np.vstack([obs_s, states[block[1]]])
            obs_t = np.concatenate([obs_t, np.full(len(block[1]), best)])
        assert first is not None
    elif objective == "uniform":
        first = np.zeros(n_tasks)
        picks = [int(i) for i in _splitmix_draws(seed, n_tasks, batch_size)]
    else:
        counts = np.zeros(n_tasks, np.int64)
        if task_counts is not None:
            counts[:] = np.asarray(task_counts, np.int64)
        first = -counts.astype(np.float64)
        for _ in range(batch_size):
            best = int(min(tasks_all, key=lambda c: (counts[c], c)))
            picks.append(best)
            counts[best] += 1
    ranked = np.array(sorted(tasks_all, key=lambda c: (-first[c], c)), dtype=np.int64)
    return ReferenceRanking(
        tasks=ranked,
        scores=first[ranked],
        picks=np.array(picks, dtype=np.uint32),
        effective_sample_size=ess,
    )
