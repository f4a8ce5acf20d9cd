"""Trajectory log-likelihoods of LeRobot frames for a pool request's ``traj_loglik``.

LeRobot data are frames (rows) that belong to episodes (``episode_index``), not ``(M, L)``
arrays of trajectories: :func:`episode_log_likelihoods` takes the pool's frames once per task
(the frames re-paired with task ``c``, in the same order every time), evaluates a per-row
log-likelihood (:meth:`ACTEmbedder.log_prob <amf_selector.lerobot.ACTEmbedder.log_prob>`,
:meth:`DiffusionEmbedder.log_prob <amf_selector.lerobot.DiffusionEmbedder.log_prob>`) and sums
it over each episode's frames: ``traj_loglik[i, c] = sum_{frames f of i} log pi(a_f | s_f, c)``
(docs/design.md section 3). For ``(M, L)`` tensors of a plain torch policy use
:func:`amf_selector.torch.trajectory_log_likelihoods`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch

__all__ = ["episode_log_likelihoods"]


def episode_log_likelihoods(
    log_prob: Callable[[Mapping[str, Any]], torch.Tensor],
    batch_for_task: Callable[[int], Mapping[str, Any]],
    episode: torch.Tensor,
    *,
    n_episodes: int,
    n_tasks: int,
) -> torch.Tensor:
    """``sum over each episode's frames of log pi(a | s, c)``, for every episode and task.

    Parameters
    ----------
    log_prob : callable
        ``log_prob(batch) -> Tensor[n]``, one log-likelihood per frame of a LeRobot batch, e.g.
        ``lambda b: act.log_prob(b, scale=b_hat)``.
    batch_for_task : callable
        ``batch_for_task(c)``: the pool's ``n`` frames, paired with task ``c`` the way the
        policy reads its task, with their ``action`` (after the pre-processor).
    episode : torch.Tensor, shape (n,), integer
        The episode (trajectory) of each frame, in ``[0, n_episodes)``.
    n_episodes : int
        Number of trajectories M.
    n_tasks : int
        Number of tasks T.

    Returns
    -------
    torch.Tensor, shape (M, T), float32
        On ``episode``'s device; ``traj_loglik`` of :meth:`amf_selector.Client.rank_pool` after
        ``.cpu().numpy()``.

    Raises
    ------
    ValueError
        If the shapes or ids are wrong, ``log_prob`` returns the wrong shape, an episode has no
        frame, or a log-likelihood is not finite (names the episode and task).
    """
    if not isinstance(episode, torch.Tensor) or episode.dim() != 1 or episode.is_floating_point():
        raise ValueError("episode must be an integer tensor of shape (n,): each frame's trajectory")
    if int(n_episodes) < 1 or int(n_tasks) < 1:
        raise ValueError(f"n_episodes and n_tasks must be >= 1; got {n_episodes}, {n_tasks}")
    m, t, n = int(n_episodes), int(n_tasks), int(episode.shape[0])
    if n and (int(episode.min()) < 0 or int(episode.max()) >= m):
        raise ValueError(
            f"episode ids must be in [0, {m}); got {int(episode.min())}..{int(episode.max())}"
        )
    frames = torch.bincount(episode.long(), minlength=m)
    if bool((frames == 0).any()):
        empty = torch.nonzero(frames == 0).flatten()[:8].tolist()
        raise ValueError(f"episodes {empty} have no frame: every trajectory needs its frames")
    out = torch.zeros(m, t, dtype=torch.float64, device=episode.device)
    for c in range(t):
        logp = log_prob(batch_for_task(c))
        if not isinstance(logp, torch.Tensor) or tuple(logp.shape) != (n,):
            got = tuple(logp.shape) if isinstance(logp, torch.Tensor) else type(logp).__name__
            raise ValueError(f"log_prob must return shape ({n},), one per frame; got {got}")
        out[:, c].index_add_(0, episode.long(), logp.to(out))
    bad = ~torch.isfinite(out)
    if bool(bad.any()):
        i, c = (int(v) for v in torch.nonzero(bad)[0])
        raise ValueError(
            f"{int(bad.sum())} trajectory log-likelihood(s) are not finite (the selector rejects "
            f"them), first: episode {i}, task {c}; check the policy's outputs on its frames"
        )
    return out.to(torch.float32)
