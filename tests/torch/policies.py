"""Small torch policies and the independent per-sample reference of the torch suite.

The reference is deliberately naive: a float64 copy of the model, one forward per state, the
loss written out from its formula here (not taken from ``amf_selector.torch.losses``), and
``torch.autograd.grad`` w.r.t. the head's parameters, flattened in ``named_parameters`` order.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

#: Relative tolerance on the Gram matrix of the embeddings against the float64 reference.
GRAM_RTOL = 1e-5
SQRT2 = math.sqrt(2.0)

OBS, HIDDEN, A = 6, 8, 3


def _spread_head(linear: nn.Linear, generator: torch.Generator, scale: float = 0.6) -> None:
    """Give the head weights of order 1 (a fresh init is nearly zero) and varied biases."""
    with torch.no_grad():
        linear.weight.copy_(scale * torch.randn(linear.weight.shape, generator=generator))
        if linear.bias is not None:
            linear.bias.copy_(0.4 * torch.randn(linear.bias.shape, generator=generator))


def gaussian_mlp(seed: int = 0, obs: int = OBS, hidden: int = HIDDEN, actions: int = A):
    """``nn.Sequential`` Gaussian MLP whose last Linear returns ``[mean | log_std]``; head "4"."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = nn.Sequential(
        nn.Linear(obs, 16),
        nn.Tanh(),
        nn.Linear(16, hidden),
        nn.Tanh(),
        nn.Linear(hidden, 2 * actions),
    )
    _spread_head(model[4], g)
    return model.eval()


def deterministic_mlp(seed: int = 0, obs: int = OBS, hidden: int = HIDDEN, actions: int = A):
    """``nn.Sequential`` MLP with a deterministic action head (MSE / L1); head "2"."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(obs, hidden), nn.Tanh(), nn.Linear(hidden, actions))
    _spread_head(model[2], g)
    return model.eval()


class PairPolicy(nn.Module):
    """Mean from a Linear head, a state-independent log-std parameter: returns a pair."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        self.torso = nn.Sequential(nn.Linear(OBS, HIDDEN), nn.Tanh())
        self.mean = nn.Linear(HIDDEN, A)
        _spread_head(self.mean, g)
        self.log_std = nn.Parameter(torch.tensor([-0.7, 0.1, 0.4]))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(mean, log_std)``, log_std broadcast by the loss."""
        return self.mean(self.torso(obs)), self.log_std


class NonlinearHeadPolicy(nn.Module):
    """A head with a nonlinearity inside (``head = Sequential(Linear, Tanh)``): vmap path."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        self.torso = nn.Sequential(nn.Linear(OBS, HIDDEN), nn.Tanh())
        self.head = nn.Sequential(nn.Linear(HIDDEN, 2 * A), nn.Tanh())
        _spread_head(self.head[0], g, scale=0.8)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Return ``[mean | log_std]`` squashed into (-1, 1)."""
        return self.head(self.torso(obs))


class ConvPolicy(nn.Module):
    """A 1x1 Conv1d head over a sequence (Diffusion Policy's last layer): output (n, A, L)."""

    def __init__(self, seed: int = 0, channels: int = 5, length: int = 4) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.length = length
        self.torso = nn.Sequential(nn.Conv1d(2, channels, 3, padding=1), nn.Mish())
        self.head = nn.Conv1d(channels, A, 1)
        with torch.no_grad():
            self.head.weight.mul_(3.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs`` of shape (n, 2, L)."""
        return self.head(self.torso(obs))


class ChunkPolicy(nn.Module):
    """An action-chunk policy (ACT-like): a Linear head applied to (n, chunk, H)."""

    def __init__(self, seed: int = 0, chunk: int = 5) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        self.chunk = chunk
        self.torso = nn.Linear(OBS, chunk * HIDDEN)
        self.action_head = nn.Linear(HIDDEN, A)
        _spread_head(self.action_head, g)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, None]:
        """Map a LeRobot-style dict to ``(actions_hat (n, chunk, A), extras)``."""
        h = torch.tanh(self.torso(batch["observation.state"]))
        return self.action_head(h.reshape(-1, self.chunk, HIDDEN)), None


# ----------------------------------------------------------------------------------------------
# The reference


def per_sample_reference(
    model: nn.Module,
    head_name: str,
    rows: int,
    forward: Callable[[nn.Module, int], object],
    loss_of_row: Callable[[object, int], torch.Tensor],
) -> np.ndarray:
    """One ``torch.autograd.grad`` per row of a float64 copy of the model.

    ``forward(model64, i)`` runs the float64 model on row i alone (a batch of one);
    ``loss_of_row(output, i)`` is that row's scalar loss. Returns float64 ``(rows, d)``.
    """
    model64 = copy.deepcopy(model).double()
    params = list(model64.get_submodule(head_name).parameters())
    out = []
    for i in range(rows):
        loss = loss_of_row(forward(model64, i), i)
        grads = torch.autograd.grad(loss, params)
        out.append(torch.cat([g.reshape(-1) for g in grads]).numpy())
    return np.stack(out)


def gaussian_row_loss(mean: torch.Tensor, log_std: torch.Tensor, label: str, action, noise):
    """Return one row's loss (or Fisher surrogate), from docs/design.md#embeddings-amf-nn."""
    std = torch.exp(log_std)
    if label == "expected":
        # d/dtheta of sum_i mean_i / sigma_i + sqrt(2) log_std_i, coefficients held fixed.
        return torch.sum(mean / std.detach() + SQRT2 * log_std)
    if label == "sampled":
        action = (mean + std * noise).detach()
    z = (action - mean) / std
    return torch.sum(0.5 * z * z + log_std)


def mse_row_loss(y: torch.Tensor, label: str, action, noise, scale: float = 1.0):
    """0.5 ((y - a) / scale)^2 summed, or its Fisher surrogate y / scale."""
    if label == "expected":
        return torch.sum(y / scale)
    if label == "sampled":
        action = (y + scale * noise).detach()
    return torch.sum(0.5 * ((y - action) / scale) ** 2)


def l1_row_loss(y: torch.Tensor, label: str, action, noise, scale: float = 1.0):
    """|y - a| / scale summed, or its Fisher surrogate y / scale."""
    if label == "expected":
        return torch.sum(y / scale)
    if label == "sampled":
        action = (y + scale * noise).detach()
    return torch.sum(torch.abs(y - action) / scale)


def assert_gram_close(got: torch.Tensor | np.ndarray, ref: np.ndarray, rtol: float = GRAM_RTOL):
    """Check that the Gram matrix equals the reference's to ``rtol`` (relative to its max)."""
    e = np.asarray(got, dtype=np.float64)
    assert e.shape == ref.shape, f"shape {e.shape} != reference {ref.shape}"
    gram, gram_ref = e @ e.T, ref @ ref.T
    scale = np.max(np.abs(gram_ref))
    assert scale > 0, "degenerate reference: all embeddings are zero"
    err = np.max(np.abs(gram - gram_ref)) / scale
    assert err <= rtol, f"Gram matrix relative error {err:.3g} > {rtol:g}"
    np.testing.assert_allclose(e, ref, rtol=1e-4, atol=1e-5 * np.max(np.abs(ref)))
