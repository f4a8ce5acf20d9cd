"""Trajectory log-likelihoods for the selector's importance weights (``traj_loglik``).

A pool request (:meth:`amf_selector.Client.rank_pool`) re-weights every collected trajectory
``i`` for every task ``c`` by ``log w_i(c) = traj_loglik[i, c] - traj_loglik[i, own task]``
(docs/design.md#pool-request), where ``traj_loglik[i, c] = sum_t log pi(a_t | s_t, c)``:
the policy's log-likelihood of the trajectory's actions with its states re-paired with task ``c``.
:func:`trajectory_log_likelihoods` computes the whole ``[M, T]`` matrix in batched forwards
(every task of a chunk of trajectories in one call) under ``torch.no_grad``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["trajectory_log_likelihoods"]

LogProb = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def trajectory_log_likelihoods(
    log_prob: LogProb,
    states: torch.Tensor,
    actions: torch.Tensor,
    *,
    n_tasks: int,
    mask: torch.Tensor | None = None,
    chunk_rows: int = 16384,
) -> torch.Tensor:
    """``sum_t log pi(a_t | s_t, c)`` for every trajectory and every task.

    Parameters
    ----------
    log_prob : callable
        ``log_prob(states, tasks, actions) -> Tensor[n]``: ``log pi(a | s, c)`` of ``n`` rows
        (``states`` of shape ``(n, ...)``, ``tasks`` int64 ``(n,)``, ``actions`` ``(n, ...)``),
        e.g. ``lambda s, c, a: GaussianNLL().log_prob(policy(observe(s, c)), a)`` or an
        :class:`~amf_selector.torch.AdaptivePrior`'s ``log_prob``.
    states : torch.Tensor, shape (M, L, ...)
        The states of M trajectories of L steps (pad shorter ones and mask the padding).
    actions : torch.Tensor, shape (M, L, ...)
        Their actions.
    n_tasks : int
        Number of tasks T.
    mask : torch.Tensor, shape (M, L), optional
        1/True for real steps, 0 for padding (default: every step counts).
    chunk_rows : int, optional
        At most this many (state, task) rows per call of ``log_prob`` (at least one
        trajectory's ``L * T``).

    Returns
    -------
    torch.Tensor, shape (M, T), float32
        On the states' device; ``traj_loglik`` of :meth:`amf_selector.Client.rank_pool` after
        ``.cpu().numpy()``.

    Raises
    ------
    ValueError
        If the shapes disagree, ``n_tasks`` < 1, ``log_prob`` returns the wrong shape, or a
        log-likelihood is not finite (names the trajectory and task).
    """
    if not isinstance(states, torch.Tensor) or not isinstance(actions, torch.Tensor):
        raise TypeError("states and actions must be torch tensors of shape (M, L, ...)")
    if states.dim() < 2 or actions.dim() < 2:
        raise ValueError(
            f"states and actions need shape (M trajectories, L steps, ...); got "
            f"{tuple(states.shape)} and {tuple(actions.shape)}"
        )
    m, steps = states.shape[:2]
    if actions.shape[:2] != (m, steps):
        raise ValueError(
            f"actions must have shape ({m}, {steps}, ...) like states; got {tuple(actions.shape)}"
        )
    if mask is not None and tuple(mask.shape) != (m, steps):
        raise ValueError(f"mask must have shape ({m}, {steps}); got {tuple(mask.shape)}")
    if int(n_tasks) < 1:
        raise ValueError(f"n_tasks must be >= 1; got {n_tasks}")
    t = int(n_tasks)
    device = states.device
    out = torch.empty(m, t, dtype=torch.float32, device=device)
    per_chunk = max(1, int(chunk_rows) // max(1, steps * t))
    tasks_of = torch.arange(t, device=device, dtype=torch.int64)
    with torch.no_grad():
        for start in range(0, m, per_chunk):
            stop = min(start + per_chunk, m)
            k = stop - start
            # Row order: task-major, then trajectory, then step: (T, k, L) after the reshape.
            s = states[start:stop].flatten(0, 1)
            a = actions[start:stop].flatten(0, 1)
            rows = k * steps
            s_all = s.repeat(t, *([1] * (s.dim() - 1)))
            a_all = a.repeat(t, *([1] * (a.dim() - 1)))
            c_all = tasks_of.repeat_interleave(rows)
            logp = log_prob(s_all, c_all, a_all)
            if not isinstance(logp, torch.Tensor) or tuple(logp.shape) != (t * rows,):
                raise ValueError(
                    f"log_prob must return shape ({t * rows},) for {t * rows} rows; got "
                    f"{tuple(logp.shape) if isinstance(logp, torch.Tensor) else type(logp)}"
                )
            logp = logp.reshape(t, k, steps)
            if mask is not None:  # where, not a product: padding may hold -inf
                logp = torch.where(mask[start:stop].ne(0), logp, 0.0)  # (k, L) over (T, k, L)
            out[start:stop] = logp.sum(dim=2).T.to(torch.float32)
    bad = ~torch.isfinite(out)
    if bool(bad.any()):
        i, c = (int(v) for v in torch.nonzero(bad)[0])
        raise ValueError(
            f"{int(bad.sum())} trajectory log-likelihood(s) are not finite (the selector "
            f"rejects them), first: trajectory {i}, task {c} ({float(out[i, c])}); check the "
            "policy's outputs on those states"
        )
    return out
