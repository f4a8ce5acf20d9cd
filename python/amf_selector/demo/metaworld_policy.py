"""The Metaworld demo's torch policy: an MLP Gaussian on (state, task), its training and its actor.

:class:`GaussianMLP` maps a policy input (a Metaworld state and the one-hot task code,
:func:`~amf_selector.demo.metaworld_env.observe`) through a standardisation
layer and a ReLU MLP torso to one linear head ``head`` with ``2 A`` outputs ``[mean | raw]``;
the log standard deviation is ``raw`` squashed into ``[log_std_min, log_std_max]``. It returns
``[mean | log_std]``, the layout :class:`amf_selector.torch.GaussianNLL` reads, so
``Embedder(policy, head="head")`` embeds it and :class:`amf_selector.torch.AdaptivePrior` mixes
it with its frozen pre-trained copy.

:func:`fit` runs minibatch Adam on any per-row loss (behavioural cloning of the policy, or the
adaptive prior's negative log posterior). :class:`PolicyActor` runs a policy in the rollout
workers of :class:`~amf_selector.demo.metaworld_env.Rollouts`: the deterministic action, or a
sample drawn from a generator seeded by the episode's seed, so a rollout does not depend on
how many workers ran it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from .metaworld_env import StepFn

__all__ = ["GaussianMLP", "PolicyActor", "fit"]


class GaussianMLP(nn.Module):
    """A Gaussian policy: standardised input, ReLU MLP torso, one linear head ``[mean | raw]``.

    Parameters
    ----------
    obs_dim : int
        Size of the policy input (state and task code).
    action_dim : int, optional
        Action size A (Metaworld: 4).
    hidden : sequence of int, optional
        Widths of the hidden layers; the last is the head's input size H, so a loss-gradient
        embedding has ``2 A (H + 1)`` entries.
    log_std_range : tuple of float, optional
        Bounds of the log standard deviation. The lower bound keeps a policy cloned from a
        deterministic expert from collapsing to a point mass (whose likelihood ratios, the
        selector's importance weights, would be all-or-nothing).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int = 4,
        hidden: Sequence[int] = (256, 256),
        log_std_range: tuple[float, float] = (math.log(0.05), math.log(1.0)),
    ) -> None:
        super().__init__()
        if obs_dim < 1 or action_dim < 1 or not hidden or min(hidden) < 1:
            raise ValueError("obs_dim, action_dim and every hidden width must be >= 1")
        low, high = (float(v) for v in log_std_range)
        if not low < high:
            raise ValueError(f"log_std_range must be (low, high) with low < high; got {low, high}")
        self.action_dim = int(action_dim)
        self.log_std_min, self.log_std_max = low, high
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_scale", torch.ones(obs_dim))
        layers: list[nn.Module] = []
        width = obs_dim
        for out in hidden:
            layers += [nn.Linear(width, out), nn.ReLU()]
            width = out
        self.torso = nn.Sequential(*layers)
        self.head = nn.Linear(width, 2 * self.action_dim)

    def set_normalizer(self, obs: torch.Tensor, dims: int, *, min_scale: float = 0.05) -> None:
        """Standardise the first ``dims`` inputs by their mean and spread in ``obs``.

        Parameters
        ----------
        obs : torch.Tensor, shape (n, obs_dim)
            Training inputs.
        dims : int
            How many leading inputs to standardise (the state); the rest (the one-hot task
            code) pass unchanged, so the code of a task absent from ``obs`` stays a 1, not a
            huge outlier.
        min_scale : float, optional
            Floor of the spread, so a coordinate that barely moves in the training data (an
            object's orientation) is not blown up at test time.
        """
        width = self.obs_mean.shape[0]
        if obs.dim() != 2 or obs.shape[1] != width or obs.shape[0] < 1:
            raise ValueError(f"obs must have shape (n >= 1, {width}); got {tuple(obs.shape)}")
        if not 0 <= dims <= width:
            raise ValueError(f"dims must be in 0..{width}; got {dims}")
        obs = obs.to(self.obs_mean.dtype)
        self.obs_mean.zero_()
        self.obs_scale.fill_(1.0)
        self.obs_mean[:dims] = obs[:, :dims].mean(dim=0)
        self.obs_scale[:dims] = torch.clamp(obs[:, :dims].std(dim=0, correction=0), min=min_scale)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Return ``[mean | log_std]`` of shape (n, 2 A) for inputs of shape (n, obs_dim)."""
        out = self.head(self.torso((obs - self.obs_mean) / self.obs_scale))
        mean, raw = out[:, : self.action_dim], out[:, self.action_dim :]
        span = self.log_std_max - self.log_std_min
        return torch.cat([mean, self.log_std_min + span * torch.sigmoid(raw)], dim=1)


def fit(
    parameters: Sequence[nn.Parameter] | dict[str, Sequence[nn.Parameter]],
    loss: Callable[[torch.Tensor], torch.Tensor],
    n_rows: int,
    *,
    steps: int,
    batch_size: int,
    lr: float | dict[str, float],
    seed: int,
) -> list[float]:
    """Minimise ``loss(rows)`` over random minibatches of ``n_rows`` rows with Adam.

    Parameters
    ----------
    parameters : sequence of torch.nn.Parameter, or dict of name -> sequence
        What is trained (a dict gives parameter groups, with a learning rate each in ``lr``).
    loss : callable
        ``loss(rows: LongTensor[b]) -> scalar``: the mean loss of those rows.
    n_rows : int
        Rows of the data set (>= 1).
    steps, batch_size : int
        Adam steps, rows per step (capped at ``n_rows``; rows drawn with replacement).
    lr : float or dict of str -> float
        Learning rate (one per group when ``parameters`` is a dict).
    seed : int
        Seed of the minibatch draws.

    Returns
    -------
    list of float
        The loss of every step.
    """
    if n_rows < 1:
        raise ValueError("fit needs at least one row of data")
    if isinstance(parameters, dict):
        if not isinstance(lr, dict) or set(lr) != set(parameters):
            raise ValueError("with parameter groups, lr must give a rate for each group")
        groups = [{"params": list(p), "lr": lr[k]} for k, p in parameters.items()]
    else:
        groups = [{"params": list(parameters), "lr": float(lr)}]  # type: ignore[arg-type]
    optimizer = torch.optim.Adam(groups)
    generator = torch.Generator().manual_seed(int(seed))
    batch = min(int(batch_size), int(n_rows))
    history = []
    for _ in range(int(steps)):
        rows = torch.randint(0, int(n_rows), (batch,), generator=generator)
        value = loss(rows)
        optimizer.zero_grad(set_to_none=True)
        value.backward()
        optimizer.step()
        history.append(float(value.detach()))
    return history


class PolicyActor:
    """Acts with a torch policy in rollout workers.

    Parameters
    ----------
    policy : torch.nn.Module
        A policy with ``mode(obs, task) -> actions`` and ``sample(obs, task, generator=...)``
        (an :class:`amf_selector.torch.AdaptivePrior`), on the CPU. It is pickled to the
        workers once per rollout.
    n_tasks : int
        Number of tasks T (the one-hot task code).
    """

    def __init__(self, policy: nn.Module, n_tasks: int) -> None:
        self.policy = policy.eval()
        self.n_tasks = int(n_tasks)

    def episode(self, task: int, seed: int, stochastic: bool) -> StepFn:
        """Return the step function of one episode of ``task``."""
        code = np.zeros(self.n_tasks, np.float32)
        code[task] = 1.0
        task_ids = torch.tensor([task], dtype=torch.int64)
        generator = torch.Generator().manual_seed(int(seed)) if stochastic else None
        policy = self.policy

        def step(raw_obs: np.ndarray, state: np.ndarray) -> np.ndarray:
            obs = torch.from_numpy(np.concatenate([state, code])[None])
            with torch.no_grad():
                if generator is None:
                    action = policy.mode(obs, task_ids)
                else:
                    action = policy.sample(obs, task_ids, generator=generator)
            return action[0].numpy()

        return step

    def mode_batch(self, states: np.ndarray, tasks: np.ndarray) -> np.ndarray:
        """Return the deterministic actions of a batch: states (n, S), tasks (n,) -> (n, A)."""
        codes = np.eye(self.n_tasks, dtype=np.float32)[tasks]
        obs = torch.from_numpy(np.concatenate([states, codes], axis=1))
        with torch.no_grad():
            return self.policy.mode(obs, torch.from_numpy(np.asarray(tasks, np.int64))).numpy()

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the policy and the task count."""
        return {"policy": self.policy, "n_tasks": self.n_tasks}
