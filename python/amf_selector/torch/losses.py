"""Behavioural-cloning losses of torch policies, with the labels AMF-NN embeds them at.

A loss sees the model's **prediction** (what the model returns, or the head's own output with
``Embedder(..., output="head")``) and turns it into *terms*: the tensors whose gradient the
loss defines (a Gaussian's ``(mean, log_std)``, a deterministic head's ``y``). For each label it
gives the per-element *coefficients* ``c`` of those terms; the embedding is then the gradient
of ``sum(c * w * term)`` w.r.t. the last layer, with ``c`` held fixed (``w`` is the element
weight of the reduction and the mask, see :func:`element_weights`):

* ``demo`` / ``sampled``: ``c`` is the gradient of the per-element loss at the label (the
  demonstrated action, or one drawn from the policy itself), so the embedding is exactly the
  per-sample gradient of the loss;
* ``expected``: ``c`` is the square root of the per-element Fisher information, so the
  embedding is deterministic and its squared norm is the expected squared norm of the loss's
  output gradient under the policy's own actions (docs/design.md#embeddings-amf-nn; the JAX
  side's convention).

=========================  ======================  =================  ======================
loss (per element)         ``demo`` at action a    ``sampled``        ``expected``
=========================  ======================  =================  ======================
Gaussian NLL, z=(a-m)/s    m: -z/s, log s: 1-z^2   a = m + s*N(0,1)   m: 1/s, log s: sqrt 2
MSE: 0.5 ((y-a)/scale)^2   y: -(a-y)/scale^2       a = y + scale*N    y: 1/scale
L1: abs(y-a)/scale         y: -sign(a-y)/scale     a = y + scale*Lap  y: 1/scale
=========================  ======================  =================  ======================

MSE is the NLL of a Gaussian of fixed standard deviation ``scale`` and L1 the NLL of a
Laplace distribution of scale ``scale`` (both up to a constant), so ``expected`` is their Fisher
form and :meth:`log_prob` their log-likelihood. torch's ``mse_loss`` is ``(y - a)**2``
averaged: a constant factor, which does not change rankings with ``normalize=True`` (the
selector's default divides the kernel by the mean squared norm of the targets).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch

__all__ = [
    "L1",
    "LABELS",
    "LOSSES",
    "MSE",
    "CallableLoss",
    "GaussianNLL",
    "element_weights",
    "resolve_loss",
]

Label = Literal["expected", "sampled", "demo"]
Reduction = Literal["sum", "mean"]
#: Labels of a loss-gradient embedding (the JAX side's names).
LABELS: tuple[str, ...] = ("expected", "sampled", "demo")
#: Names accepted by ``Embedder(loss=...)``.
LOSSES: tuple[str, ...] = ("gaussian_nll", "mse", "l1")
REDUCTIONS: tuple[str, ...] = ("sum", "mean")

_SQRT2 = math.sqrt(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def element_weights(
    shape: torch.Size, mask: torch.Tensor | None, reduction: str, dtype: torch.dtype
) -> torch.Tensor | float:
    """Weight of each element of one row's loss: the mask, divided by the row's size for "mean".

    Parameters
    ----------
    shape : torch.Size
        Shape ``(n, ...)`` of a term.
    mask : torch.Tensor, optional
        1 (or True) for elements that count, 0 for padding; its shape is a leading part of
        ``shape`` (e.g. ``(n, chunk)`` for terms of shape ``(n, chunk, A)``) and it is
        broadcast over the remaining trailing dimensions.
    reduction : {"sum", "mean"}
        ``sum``: the row's loss is the sum over its elements (a log-likelihood); ``mean``: that
        sum divided by the number of elements of one row, masked or not (as a masked mean over
        a padded action chunk is usually written, e.g. LeRobot ACT's L1).
    dtype : torch.dtype
        Dtype of the weights.

    Returns
    -------
    torch.Tensor or float
        Broadcastable to ``shape``.
    """
    scale = 1.0 / math.prod(shape[1:]) if reduction == "mean" else 1.0
    if mask is None:
        return scale
    if mask.shape != shape[: mask.dim()]:
        raise ValueError(
            f"mask must have shape {tuple(shape[:2])} or another leading part of the prediction's "
            f"shape {tuple(shape)}; got {tuple(mask.shape)}"
        )
    weights = mask.to(dtype).reshape(*mask.shape, *([1] * (len(shape) - mask.dim())))
    return weights * scale


def _check_target(name: str, target: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    if target is None:
        raise ValueError(
            f"label='demo' needs actions= : the demonstrated actions, shape {tuple(like.shape)}"
        )
    if not isinstance(target, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor; got {type(target).__name__}")
    if target.shape != like.shape:
        raise ValueError(
            f"{name} must have the prediction's shape {tuple(like.shape)}; got "
            f"{tuple(target.shape)}"
        )
    return target.to(like.dtype)


def _check_reduction(reduction: str) -> None:
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}; got {reduction!r}")


@dataclass(frozen=True)
class GaussianNLL:
    """Negative log-likelihood of a diagonal Gaussian policy ``N(mean, exp(log_std)**2)``.

    Parameters
    ----------
    layout : {"auto", "pair", "split"}, optional
        How the prediction holds the Gaussian: ``pair`` a ``(mean, log_std)`` tuple or list
        (``log_std`` broadcast to ``mean``'s shape, so a state-independent parameter vector
        works); ``split`` one tensor whose last dimension is ``[mean | log_std]`` (two equal
        halves, e.g. the output of ``nn.Linear(H, 2 * A)``); ``auto`` (default) picks ``pair``
        for a tuple or list and ``split`` for a tensor.
    reduction : {"sum", "mean"}, optional
        Reduction of a row's elements (default ``sum``: the row's negative log-likelihood).
    """

    layout: Literal["auto", "pair", "split"] = "auto"
    reduction: Reduction = "sum"
    name: ClassVar[str] = "gaussian_nll"
    noise: ClassVar[str] = "normal"

    def __post_init__(self) -> None:
        """Check the options."""
        if self.layout not in ("auto", "pair", "split"):
            raise ValueError(f"layout must be auto, pair or split; got {self.layout!r}")
        _check_reduction(self.reduction)

    def terms(self, prediction: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(mean, log_std)`` of a prediction, ``log_std`` broadcast to ``mean``."""
        layout = self.layout
        if layout == "auto":
            layout = "pair" if isinstance(prediction, tuple | list) else "split"
        if layout == "pair":
            if not (
                isinstance(prediction, tuple | list)
                and len(prediction) == 2
                and all(isinstance(p, torch.Tensor) for p in prediction)
            ):
                raise ValueError(
                    "gaussian_nll with layout 'pair' needs the prediction to be a "
                    f"(mean, log_std) pair of tensors; got {_describe(prediction)}"
                )
            mean, log_std = prediction
            try:
                log_std = log_std.expand_as(mean)
            except RuntimeError:
                raise ValueError(
                    f"log_std of shape {tuple(log_std.shape)} does not broadcast to the mean's "
                    f"shape {tuple(mean.shape)}"
                ) from None
            return mean, log_std
        if not isinstance(prediction, torch.Tensor) or prediction.dim() < 2:
            raise ValueError(
                "gaussian_nll with layout 'split' needs the prediction to be one tensor of "
                f"shape (n, ..., 2 * A) holding [mean | log_std]; got {_describe(prediction)}"
            )
        width = prediction.shape[-1]
        if width % 2:
            raise ValueError(
                f"gaussian_nll with layout 'split' needs an even last dimension [mean | log_std]; "
                f"the prediction has shape {tuple(prediction.shape)} (pass a (mean, log_std) "
                "pair, or a loss for a deterministic head: 'mse' or 'l1')"
            )
        mean, log_std = prediction.split(width // 2, dim=-1)
        return mean, log_std

    def coefficients(
        self,
        terms: Sequence[torch.Tensor],
        label: str,
        actions: torch.Tensor | None,
        noise: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-element coefficients of ``(mean, log_std)`` for a label (module docstring)."""
        mean, log_std = terms
        inv_std = torch.exp(-log_std)
        if label == "expected":
            return inv_std, torch.full_like(log_std, _SQRT2)
        if label == "sampled":
            assert noise is not None
            z = noise
        else:
            z = (_check_target("actions", actions, mean) - mean) * inv_std
        return -z * inv_std, 1.0 - z * z

    def log_prob(
        self, prediction: Any, actions: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``log pi(a | s)`` per row: summed over the row's (unmasked) elements, shape (n,)."""
        mean, log_std = self.terms(prediction)
        a = _check_target("actions", actions, mean)
        z = (a - mean) * torch.exp(-log_std)
        logp = -(0.5 * z * z + log_std + _HALF_LOG_2PI)
        return _row_sum(logp, mask)


@dataclass(frozen=True)
class _FixedScaleLoss:
    """A deterministic head's loss: the NLL of a fixed-scale distribution around ``y``.

    Subclasses give the coefficient of ``y`` and the log density as functions of the residual
    ``r = a - y`` (for ``sampled``, ``r = scale * noise``); ``expected`` is ``1 / scale`` for
    both (the square root of the location's Fisher information).
    """

    scale: float = 1.0
    reduction: Reduction = "sum"
    name: ClassVar[str] = ""
    noise: ClassVar[str] = ""

    def __post_init__(self) -> None:
        """Check the options."""
        if not (self.scale > 0.0 and math.isfinite(self.scale)):
            raise ValueError(f"scale must be a positive finite number; got {self.scale}")
        _check_reduction(self.reduction)

    def terms(self, prediction: Any) -> tuple[torch.Tensor]:
        """Return ``(y,)``: the prediction itself, one tensor of shape (n, ...)."""
        return (_deterministic_prediction(self.name, prediction),)

    def coefficients(
        self,
        terms: Sequence[torch.Tensor],
        label: str,
        actions: torch.Tensor | None,
        noise: torch.Tensor | None,
    ) -> tuple[torch.Tensor]:
        """Per-element coefficient of ``y`` for a label (module docstring)."""
        (y,) = terms
        if label == "expected":
            return (torch.full_like(y, 1.0 / self.scale),)
        if label == "sampled":
            assert noise is not None
            return (self._coefficient(self.scale * noise),)
        return (self._coefficient(_check_target("actions", actions, y) - y),)

    def log_prob(
        self, prediction: Any, actions: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Log-likelihood of ``actions`` per row (summed over unmasked elements), shape (n,)."""
        (y,) = self.terms(prediction)
        return _row_sum(self._log_density(_check_target("actions", actions, y) - y), mask)

    def _coefficient(self, residual: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _log_density(self, residual: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


@dataclass(frozen=True)
class MSE(_FixedScaleLoss):
    """Squared error ``0.5 * ((y - a) / scale)**2``: the NLL of ``N(y, scale**2)`` up to a constant.

    Parameters
    ----------
    scale : float, optional
        The Gaussian's fixed standard deviation (default 1).
    reduction : {"sum", "mean"}, optional
        Reduction of a row's elements (default ``sum``).
    """

    name: ClassVar[str] = "mse"
    noise: ClassVar[str] = "normal"

    def _coefficient(self, residual: torch.Tensor) -> torch.Tensor:
        return -residual / self.scale**2

    def _log_density(self, residual: torch.Tensor) -> torch.Tensor:
        z = residual / self.scale
        return -(0.5 * z * z + math.log(self.scale) + _HALF_LOG_2PI)


@dataclass(frozen=True)
class L1(_FixedScaleLoss):
    """Absolute error ``|y - a| / scale``: the NLL of ``Laplace(y, scale)`` up to a constant.

    Parameters
    ----------
    scale : float, optional
        The Laplace distribution's scale ``b`` (default 1; its standard deviation is
        ``sqrt(2) * b``).
    reduction : {"sum", "mean"}, optional
        Reduction of a row's elements (default ``sum``).
    """

    name: ClassVar[str] = "l1"
    noise: ClassVar[str] = "laplace"

    def _coefficient(self, residual: torch.Tensor) -> torch.Tensor:
        return -torch.sign(residual) / self.scale  # 0 where a == y, as torch's abs backward

    def _log_density(self, residual: torch.Tensor) -> torch.Tensor:
        return -(residual.abs() / self.scale + math.log(2.0 * self.scale))


@dataclass(frozen=True)
class CallableLoss:
    """A per-sample loss given as a function: ``fn(prediction, actions, **loss_inputs)``.

    ``fn`` returns a tensor of shape (n,): row i's loss, depending on row i of the prediction
    only. The embedding is its exact per-sample gradient (label ``demo``: "the loss at the
    given target"; ``actions`` may be ``None`` when ``fn`` builds its own target from
    ``loss_inputs``, e.g. a diffusion model's noise).
    """

    fn: Callable[..., torch.Tensor]
    name: ClassVar[str] = "callable"

    def per_sample(
        self, prediction: Any, actions: torch.Tensor | None, loss_inputs: dict[str, Any], n: int
    ) -> torch.Tensor:
        """Call ``fn`` and check that it returned one loss per row."""
        loss = self.fn(prediction, actions, **loss_inputs)
        if not isinstance(loss, torch.Tensor) or tuple(loss.shape) != (n,):
            raise ValueError(
                f"the loss callable must return a per-sample loss of shape ({n},); got "
                f"{_describe(loss)}"
            )
        return loss


NamedLoss = GaussianNLL | MSE | L1
Loss = NamedLoss | CallableLoss


def resolve_loss(loss: str | Loss | Callable[..., torch.Tensor]) -> Loss:
    """Return the loss object for a name, an instance or a callable."""
    if isinstance(loss, GaussianNLL | MSE | L1 | CallableLoss):
        return loss
    if isinstance(loss, str):
        named: dict[str, Loss] = {"gaussian_nll": GaussianNLL(), "mse": MSE(), "l1": L1()}
        if loss not in named:
            raise ValueError(
                f"loss must be one of {LOSSES}, a GaussianNLL / MSE / L1 instance or a callable "
                f"loss(prediction, actions, **loss_inputs) -> Tensor[n]; got {loss!r}"
            )
        return named[loss]
    if callable(loss):
        return CallableLoss(loss)
    raise TypeError(f"loss must be a name, a loss object or a callable; got {type(loss).__name__}")


def _row_sum(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    weights = element_weights(values.shape, mask, "sum", values.dtype)
    return (values * weights).reshape(values.shape[0], -1).sum(dim=1)


def _deterministic_prediction(name: str, prediction: Any) -> torch.Tensor:
    if not isinstance(prediction, torch.Tensor) or prediction.dim() < 1:
        raise ValueError(
            f"{name} needs the prediction to be one tensor of shape (n, ...); got "
            f"{_describe(prediction)} (a (mean, log_std) pair is for loss='gaussian_nll'; pick "
            "one tensor with Embedder(output=...))"
        )
    return prediction


def _describe(value: Any) -> str:
    if isinstance(value, torch.Tensor):
        return f"a tensor of shape {tuple(value.shape)}"
    if isinstance(value, tuple | list):
        return f"a {type(value).__name__} of {len(value)} ({', '.join(map(_describe, value))})"
    return f"a {type(value).__name__}"
