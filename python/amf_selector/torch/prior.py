"""The adaptive prior of a torch Gaussian policy: ``pi = alpha(c) pi_theta + (1 - alpha(c)) pi_0``.

Fine-tuning on a few demonstrations of the picked tasks makes a policy forget the others. The
adaptive prior (docs/design.md#forgetting-the-adaptive-prior; the JAX side's
:mod:`amf_selector.jax.policy`) holds that off: the fine-tuned policy is the mixture

    pi(a | s, c) = alpha(c) * pi_theta(a | s, c) + (1 - alpha(c)) * pi_0(a | s, c)

of the trainable policy ``pi_theta`` (initialised at the pre-trained weights) and a frozen copy
``pi_0`` of them, with one learned weight ``alpha(c) = sigmoid(alpha_logit[c])`` per task,
trained with ``theta`` by maximum likelihood on the demonstrations and penalised toward its
prior ``alpha0`` by ``strength * sum_c (alpha_logit[c] - logit(alpha0))**2``. A task never
demonstrated keeps ``alpha(c) = alpha0 < 1/2`` and acts with ``pi_0``; a demonstrated task
whose demonstrations ``pi_theta`` explains better moves ``alpha(c)`` toward 1.

The deterministic action (:meth:`AdaptivePrior.mode`) is the mean of the component with the
higher density at its own mean, ``argmax_k w_k / prod_i sigma_k,i``: close to the mixture's
mode when the components are far apart, and exactly ``pi_0``'s mean for untouched tasks.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from .losses import GaussianNLL

__all__ = ["AdaptivePrior"]


class AdaptivePrior(nn.Module):
    """A Gaussian policy mixed per task with its frozen pre-trained copy.

    Parameters
    ----------
    policy : torch.nn.Module
        The pre-trained policy: ``policy(obs)`` returns a Gaussian as ``gaussian`` reads it
        (a ``(mean, log_std)`` pair or one tensor ``[mean | log_std]``). It becomes the
        trainable ``pi_theta`` (:attr:`policy`); embed this module with
        :class:`~amf_selector.torch.Embedder`.
    n_tasks : int
        Number of tasks T (the length of :attr:`alpha_logit`).
    alpha0 : float, optional
        Prior weight of ``pi_theta`` for every task, in (0, 1) (default 0.2).
    strength : float, optional
        Penalty ``strength * sum_c (alpha_logit[c] - logit(alpha0))**2``, >= 0 (default 0.05).
    prior : torch.nn.Module, optional
        The frozen ``pi_0`` (default: a deep copy of ``policy`` made now).
    gaussian : GaussianNLL, optional
        How a policy output maps to ``(mean, log_std)`` (default ``GaussianNLL()``, layout
        ``auto``).

    Attributes
    ----------
    policy : torch.nn.Module
        ``pi_theta``.
    prior : torch.nn.Module
        ``pi_0``: no gradients, always in eval mode.
    alpha_logit : torch.nn.Parameter, shape (T,)
        ``logit(alpha(c))``, initialised at ``logit(alpha0)``.

    Examples
    --------
    >>> mixed = AdaptivePrior(pretrained, n_tasks=T)            # doctest: +SKIP
    >>> opt = torch.optim.Adam(p for p in mixed.parameters() if p.requires_grad)
    >>> loss = mixed.loss(obs, task, action)                     # scalar
    >>> loss.backward(); opt.step()
    >>> action = mixed.mode(obs, task)                           # or mixed.sample(...)
    """

    def __init__(
        self,
        policy: nn.Module,
        n_tasks: int,
        *,
        alpha0: float = 0.2,
        strength: float = 0.05,
        prior: nn.Module | None = None,
        gaussian: GaussianNLL | None = None,
    ) -> None:
        super().__init__()
        if not 0.0 < alpha0 < 1.0:
            raise ValueError(f"alpha0 must be in (0, 1); got {alpha0}")
        if not strength >= 0.0:
            raise ValueError(f"strength must be >= 0; got {strength}")
        if int(n_tasks) < 1:
            raise ValueError(f"n_tasks must be >= 1; got {n_tasks}")
        self.alpha0 = float(alpha0)
        self.strength = float(strength)
        self.gaussian = gaussian or GaussianNLL()
        self.policy = policy
        self.prior = copy.deepcopy(policy) if prior is None else prior
        self.prior.requires_grad_(False)
        self.prior.eval()
        device = next(policy.parameters()).device
        self.alpha_logit = nn.Parameter(
            torch.full((int(n_tasks),), self.logit0, dtype=torch.float32, device=device)
        )

    @property
    def logit0(self) -> float:
        """``logit(alpha0)``."""
        return math.log(self.alpha0 / (1.0 - self.alpha0))

    @property
    def n_tasks(self) -> int:
        """Number of tasks T."""
        return int(self.alpha_logit.shape[0])

    def train(self, mode: bool = True) -> AdaptivePrior:
        """Set the training mode of ``pi_theta``; ``pi_0`` stays in eval mode."""
        super().train(mode)
        self.prior.eval()
        return self

    def _task(self, task: torch.Tensor, rows: int) -> torch.Tensor:
        if not isinstance(task, torch.Tensor) or task.dtype not in (torch.int32, torch.int64):
            raise TypeError("task must be an integer tensor of shape (n,)")
        if tuple(task.shape) != (rows,):
            raise ValueError(
                f"task must have shape ({rows},), one task per row; got {tuple(task.shape)}"
            )
        if rows and (int(task.min()) < 0 or int(task.max()) >= self.n_tasks):
            raise ValueError(
                f"task ids must be in [0, {self.n_tasks}); got {int(task.min())}..{int(task.max())}"
            )
        return task.long()

    def alpha(self, task: torch.Tensor) -> torch.Tensor:
        """``alpha(c) = sigmoid(alpha_logit[c])`` per row, strictly inside (0, 1)."""
        return torch.sigmoid(self.alpha_logit[self._task(task, int(task.shape[0]))])

    def _components(
        self, obs: Any
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        mean_t, ls_t = self.gaussian.terms(self.policy(obs))
        with torch.no_grad():
            mean_0, ls_0 = self.gaussian.terms(self.prior(obs))
        return mean_t, ls_t, mean_0, ls_0

    def log_prob(self, obs: Any, task: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``log(alpha(c) pi_theta(a|s,c) + (1 - alpha(c)) pi_0(a|s,c))`` per row, shape (n,)."""
        self._task(task, int(action.shape[0]))
        logp_t = self.gaussian.log_prob(self.policy(obs), action)
        with torch.no_grad():
            logp_0 = self.gaussian.log_prob(self.prior(obs), action)
        return self.mix(task, logp_t, logp_0)

    def mix(
        self, task: torch.Tensor, logp_theta: torch.Tensor, logp_0: torch.Tensor
    ) -> torch.Tensor:
        """Return the mixture's log-likelihood per row from each component's, shape (n,).

        ``log(alpha(c) exp(logp_theta) + (1 - alpha(c)) exp(logp_0))``. It does not look at
        what the components are, so a policy whose likelihood is not this module's Gaussian
        (LeRobot's ACT, whose L1 loss is a Laplace likelihood of its action chunk;
        ``python/amf_selector/lerobot/README.md``) gets the same weights and, with
        :meth:`posterior_loss`, the same training objective from its own log-likelihoods.

        Parameters
        ----------
        task : torch.Tensor, shape (n,), integer
            Each row's task.
        logp_theta, logp_0 : torch.Tensor, shape (n,)
            ``log pi_theta(a | s, c)`` (with gradients when training) and ``log pi_0(a | s, c)``.
        """
        if tuple(logp_theta.shape) != tuple(logp_0.shape) or logp_theta.dim() != 1:
            raise ValueError(
                "logp_theta and logp_0 must both have shape (n,); got "
                f"{tuple(logp_theta.shape)} and {tuple(logp_0.shape)}"
            )
        logit = self.alpha_logit[self._task(task, int(logp_theta.shape[0]))]
        return torch.logaddexp(F.logsigmoid(logit) + logp_theta, F.logsigmoid(-logit) + logp_0)

    def penalty(self) -> torch.Tensor:
        """``strength * sum_c (alpha_logit[c] - logit(alpha0))**2``."""
        return self.strength * torch.sum((self.alpha_logit - self.logit0) ** 2)

    def loss(
        self,
        obs: Any,
        task: torch.Tensor,
        action: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Negative log posterior per demonstrated row (the JAX side's ``mixture_loss``).

        ``(penalty - sum_rows mask * log pi(a | s, c)) / max(sum(mask), 1)``: the summed
        mixture log-likelihood of the rows that count plus the Gaussian log prior of the logits,
        divided by the number of rows so that the learning rate does not depend on the data
        size.
        """
        return self.posterior_loss(self.log_prob(obs, task, action), mask)

    def posterior_loss(self, logp: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`loss` from the mixture's log-likelihood per row (:meth:`log_prob`, :meth:`mix`).

        ``(penalty - sum_rows mask * logp) / max(sum(mask), 1)``, a scalar.
        """
        if mask is None:
            weights = torch.ones_like(logp)
        else:
            if tuple(mask.shape) != tuple(logp.shape):
                raise ValueError(
                    f"mask must have shape {tuple(logp.shape)}; got {tuple(mask.shape)}"
                )
            weights = mask.to(logp.dtype)
        rows = torch.clamp(weights.sum(), min=1.0)
        return (self.penalty() - torch.sum(torch.where(weights > 0, logp * weights, 0.0))) / rows

    @torch.no_grad()
    def mode(self, obs: Any, task: torch.Tensor) -> torch.Tensor:
        """Deterministic action: the mean of the component with the larger peak density."""
        mean_t, ls_t, mean_0, ls_0 = self._components(obs)
        logit = self.alpha_logit[self._task(task, int(mean_t.shape[0]))]
        peak_t = F.logsigmoid(logit) - ls_t.reshape(ls_t.shape[0], -1).sum(dim=1)
        peak_0 = F.logsigmoid(-logit) - ls_0.reshape(ls_0.shape[0], -1).sum(dim=1)
        pick = (peak_t >= peak_0).reshape(-1, *([1] * (mean_t.dim() - 1)))
        return torch.where(pick, mean_t, mean_0)

    def forward(self, obs: Any, task: torch.Tensor) -> torch.Tensor:
        """Return the deterministic action (:meth:`mode`)."""
        return self.mode(obs, task)

    @torch.no_grad()
    def sample(
        self, obs: Any, task: torch.Tensor, *, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """One action per row drawn from the mixture: a component, then its Gaussian."""
        mean_t, ls_t, mean_0, ls_0 = self._components(obs)
        rows = int(mean_t.shape[0])
        alpha = self.alpha(task)
        u = torch.rand(rows, generator=generator, device=mean_t.device, dtype=mean_t.dtype)
        use_theta = (u < alpha).reshape(-1, *([1] * (mean_t.dim() - 1)))
        mean = torch.where(use_theta, mean_t, mean_0)
        log_std = torch.where(use_theta, ls_t, ls_0)
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + torch.exp(log_std) * eps
