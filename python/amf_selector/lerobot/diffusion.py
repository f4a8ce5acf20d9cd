"""AMF-NN embeddings and action likelihoods of a LeRobot Diffusion Policy (``DiffusionPolicy``).

Diffusion Policy predicts a ``horizon``-step action chunk by denoising; its last layer is the
U-Net's final 1x1 convolution ``diffusion.unet.final_conv[1]`` (``Conv1d(down_dims[0],
action_dim, 1)``). Its training loss (``DiffusionModel.compute_loss``) draws, per row, one noise
``eps ~ N(0, I)`` of the chunk's shape and one timestep ``t ~ U{0, ..., T-1}`` (``T =
num_train_timesteps``), noises the demonstrated chunk to ``x_t = sqrt(abar_t) a + sqrt(1 -
abar_t) eps`` and regresses the U-Net's output on ``eps`` (``prediction_type="epsilon"``) or
``a`` (``"sample"``) by mean squared error (masked by ``action_is_pad`` when
``do_mask_loss_for_padding``). Those draws make the loss, and its gradient, random.

:class:`DiffusionEmbedder` fixes them per row and averages over several timesteps:

* **Draws.** Row ``r`` (its global index ``row_offset + i``) gets ``K = timesteps_per_row``
  pairs ``(eps_rk, t_rk)`` from the counter-based generator of
  :func:`amf_selector.torch.row_noise`, seeded by ``(seed, r)``: a pure function of the seed and
  the row, the same whichever chunk, batch or device the row is in, and the same for a state
  paired with every task (common random numbers, so tasks are compared on equal draws).
* **Stratified timesteps.** ``t_rk = floor((k + u_rk) * T / K)`` with ``u_rk ~ U(0, 1)``: one
  timestep from each of ``K`` equal strata of ``[0, T)``. Each ``t_rk`` averaged over ``k`` is
  uniform on ``{0..T-1}``, so the mean over ``k`` of the per-draw loss is an unbiased estimate of
  LeRobot's expected denoising loss, and it always covers low, middle and high noise levels,
  whose gradients differ most (one i.i.d. draw per row, what ``compute_loss`` uses, makes the
  embedding of a state mostly a function of its one random noise level).
* **How many.** ``K = 8`` by default, measured by ``benches/lerobot_embeddings.py`` (small
  config, 64 rows, after 300 training steps): the normalised Gram matrix of the embeddings (the
  selector's kernel) is within 0.16 (relative Frobenius) of a ``K = T`` run, against 0.82 for
  LeRobot's own single draw (``K = 1``); beyond 8 the error falls roughly as ``1/sqrt(K)`` (0.11
  at 16, 0.09 at 32). It costs ``K`` U-Net passes per row; the observation encoder (the ResNet
  of image policies) runs once per row, not ``K`` times.

The embedding of row ``r`` is then the gradient w.r.t. ``final_conv[1]`` of
``mean_k loss(r; eps_rk, t_rk)``, where ``loss(r; eps, t)`` is exactly what LeRobot's
``policy.forward(batch)`` returns for the one-row batch ``r`` when its own ``torch.randn`` and
``torch.randint`` draws are ``eps`` and ``t`` (tested through the real class). The loss is
evaluated at the demonstrated chunk, so every row needs ``action``: embed targets and
candidates at the actions that go with their states (the expert's, or the policy's own chunk
for rollout states).

For importance weights a diffusion model has no tractable likelihood; :meth:`elbo` gives the
DDPM evidence lower bound with the scheduler's own betas (see there), estimated on the same
draws.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from amf_selector.torch import (
    ChunkCopy,
    Embedder,
    HostCopy,
    NonFiniteEmbeddingError,
    TensorCopy,
    check_out,
    row_noise,
    write_chunks,
)

from .batch import ACTION, ACTION_IS_PAD, BatchSpec, policy_batch, row_weights

__all__ = ["DiffusionEmbedder"]

_HEAD = "unet.final_conv.1"
OBS_IMAGES = "observation.images"


class _Denoiser(nn.Module):
    """The U-Net as the loss calls it: ``unet(noisy_chunk, timesteps, global_cond=cond)``."""

    def __init__(self, unet: nn.Module) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, noisy: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor):
        """Return the U-Net's output, shape ``(n, horizon, action_dim)``."""
        return self.unet(noisy, timesteps, global_cond=cond)


def _weighted_squared_error(
    predicted: torch.Tensor, target: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """Per-row ``sum(weight * (predicted - target)**2)``: LeRobot's MSE with its mask and mean."""
    return (weight * (predicted - target) ** 2).sum(dim=(1, 2))


def _check_diffusion(policy: Any) -> None:
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    if not isinstance(policy, DiffusionPolicy):
        raise TypeError(f"policy must be a lerobot DiffusionPolicy; got {type(policy).__name__}")
    if policy.training:
        raise ValueError(
            "the Diffusion policy is in training mode (random crops of the images, batch-norm "
            "statistics of the batch), so its embeddings would depend on the batch: call "
            "policy.eval() first"
        )


class DiffusionEmbedder:
    """Per-state embeddings of a Diffusion Policy: denoising-loss gradients w.r.t. the last conv.

    Parameters
    ----------
    policy : lerobot.policies.diffusion.modeling_diffusion.DiffusionPolicy
        The policy, in ``eval()`` mode (checked at every call).
    timesteps_per_row : int, optional
        ``K``, stratified timesteps (and noises) per row, 1 to ``num_train_timesteps``
        (default 8; module docstring).
    chunk_rows : int, optional
        Rows per forward (default 64; the U-Net runs on ``chunk_rows * K`` chunks).

    Attributes
    ----------
    embedder : amf_selector.torch.Embedder
        The generic embedder on the U-Net (head ``unet.final_conv.1``, ``torch.func`` path)
        with the per-row loss ``sum(w * (unet(x_t, t, cond) - target)**2)``, ``w`` LeRobot's
        mean (and mask) divided by ``K``.
    spec : amf_selector.lerobot.batch.BatchSpec
        The keys and per-row shapes Diffusion Policy reads (``(n_obs_steps, ...)`` per input,
        ``(horizon, action_dim)`` for ``action``).
    """

    def __init__(
        self, policy: nn.Module, *, timesteps_per_row: int = 8, chunk_rows: int = 64
    ) -> None:
        _check_diffusion(policy)
        self.policy = policy
        config = policy.config
        self.spec = BatchSpec.from_config(
            "Diffusion Policy", config, obs_steps=config.n_obs_steps, chunk=config.horizon
        )
        self.scheduler = policy.diffusion.noise_scheduler
        self.n_timesteps = int(self.scheduler.config.num_train_timesteps)
        k = int(timesteps_per_row)
        if not 1 <= k <= self.n_timesteps:
            raise ValueError(
                f"timesteps_per_row must be in [1, {self.n_timesteps}] (num_train_timesteps); "
                f"got {timesteps_per_row}"
            )
        self.timesteps_per_row = k
        if int(chunk_rows) < 1:
            raise ValueError(f"chunk_rows must be >= 1; got {chunk_rows}")
        self.chunk_rows = int(chunk_rows)
        self.embedder = Embedder(
            _Denoiser(policy.diffusion.unet),
            _HEAD,
            loss=_weighted_squared_error,
            chunk_rows=self.chunk_rows * k,
        )

    @property
    def device(self) -> torch.device:
        """The policy's device: every tensor of a batch must be on it."""
        return self.embedder.device

    def dim(self) -> int:
        """Embedding width: ``action_dim * (down_dims[0] + 1)``."""
        return self.embedder.dim()

    # ------------------------------------------------------------------------------------------
    # The draws

    def draws(
        self, n: int, *, seed: int = 0, row_offset: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Return the noises and timesteps of rows ``row_offset .. row_offset + n - 1``.

        Returns
        -------
        eps : torch.Tensor, shape (n, K, horizon, action_dim), float32
            Standard normal noise.
        timesteps : torch.Tensor, shape (n, K), int64
            ``t_rk`` in stratum ``k``: ``floor(k * T / K) <= t_rk < ceil((k + 1) * T / K)``.
        """
        k, horizon, a = self.timesteps_per_row, self.spec.chunk, self.spec.action_dim
        rows = torch.arange(row_offset, row_offset + n, device=self.device)
        z = row_noise(seed, rows, (k, horizon * a + 1), dtype=torch.float64)
        eps = z[:, :, :-1].reshape(n, k, horizon, a).to(torch.float32)
        u = 0.5 * torch.special.erfc(-z[:, :, -1] / math.sqrt(2.0))  # Phi(z): uniform on (0, 1)
        strata = torch.arange(k, device=self.device, dtype=torch.float64)
        t = torch.floor((strata + u) * (self.n_timesteps / k)).to(torch.int64)
        return eps, t.clamp_(0, self.n_timesteps - 1)

    # ------------------------------------------------------------------------------------------
    # Embeddings

    def __call__(
        self, batch: Mapping[str, Any], *, seed: int = 0, row_offset: int = 0
    ) -> torch.Tensor:
        """Embed a LeRobot batch (after the policy's pre-processor).

        Parameters
        ----------
        batch : mapping of str to torch.Tensor
            Diffusion Policy's input features, each ``(n, n_obs_steps, *feature.shape)``;
            ``action`` ``(n, horizon, action_dim)`` (required: the loss is taken at it);
            ``action_is_pad`` ``(n, horizon)`` (optional; used when the config's
            ``do_mask_loss_for_padding`` is set, as LeRobot does). Other keys are ignored.
        seed : int, optional
            Seed of the draws (default 0).
        row_offset : int, optional
            Global index of row 0: row ``i`` gets the draws of row ``row_offset + i``.

        Returns
        -------
        torch.Tensor, shape (n, dim()), float32, on the policy's device
        """
        rows, n = self._rows(batch, seed, row_offset)
        if n == 0:
            return torch.empty(0, self.dim(), device=self.device)
        sink = TensorCopy(n, self.device)
        write_chunks(
            lambda a, b: self._chunk(rows, seed, row_offset, a, b), n, self.chunk_rows, sink
        )
        assert sink.result is not None
        return sink.result

    def write(
        self,
        batch: Mapping[str, Any],
        *,
        out: np.ndarray,
        seed: int = 0,
        row_offset: int = 0,
        copy: ChunkCopy | None = None,
    ) -> np.ndarray:
        """Embed a batch chunk by chunk into ``out`` (a loan's view); see :meth:`__call__`.

        The batch and ``out`` are checked before anything is computed or written.
        """
        rows, n = self._rows(batch, seed, row_offset)
        check_out(out, n, self.dim())
        if n:
            compute = lambda a, b: self._chunk(rows, seed, row_offset, a, b)  # noqa: E731
            write_chunks(compute, n, self.chunk_rows, copy or HostCopy(out))
        return out

    def _rows(
        self, batch: Mapping[str, Any], seed: int, row_offset: int
    ) -> tuple[dict[str, torch.Tensor], int]:
        _check_diffusion(self.policy)
        if not isinstance(seed, int):
            raise TypeError(f"seed must be an int; got {type(seed).__name__}")
        if not isinstance(row_offset, int) or row_offset < 0:
            raise ValueError(f"row_offset must be an int >= 0; got {row_offset!r}")
        rows, n = policy_batch(batch, self.spec, need_action=True)
        for key, value in rows.items():
            if value.device != self.device:
                raise ValueError(
                    f"batch[{key!r}] is on {value.device} but the policy is on {self.device}: "
                    f"move the batch with .to({str(self.device)!r}) (LeRobot's pre-processor "
                    "does it)"
                )
        if row_offset + n > 2**32:
            raise ValueError(f"row_offset + rows must be <= 2**32; got {row_offset} + {n}")
        return rows, n

    def _denoising_inputs(
        self, rows: dict[str, torch.Tensor], seed: int, first_row: int
    ) -> tuple[
        tuple[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor
    ]:
        """Return the U-Net's inputs for every (row, draw), row-major: ``n * K`` of them.

        Returns ``(noisy, timesteps, cond)``, the regression target, the per-element weights
        (LeRobot's masked mean on one row) and the timesteps again as ``(n, K)``.
        """
        n = rows[ACTION].shape[0]
        k = self.timesteps_per_row
        with torch.no_grad():
            cond = self.policy.diffusion._prepare_global_conditioning(_stack_images(rows, self))
        eps, t = self.draws(n, seed=seed, row_offset=first_row)
        action = rows[ACTION].unsqueeze(1).expand(n, k, *self.spec.action_shape)
        noisy = self.scheduler.add_noise(action.flatten(0, 1), eps.flatten(0, 1), t.flatten())
        if self.policy.config.prediction_type == "epsilon":
            target = eps.flatten(0, 1)
        elif self.policy.config.prediction_type == "sample":
            target = action.flatten(0, 1)
        else:
            raise ValueError(
                f"unsupported prediction_type {self.policy.config.prediction_type!r} "
                "(LeRobot supports 'epsilon' and 'sample')"
            )
        pad = rows.get(ACTION_IS_PAD) if self.policy.config.do_mask_loss_for_padding else None
        weights = row_weights(pad, n, self.spec, dtype=noisy.dtype, device=noisy.device)
        weights = weights.repeat_interleave(k, dim=0).unsqueeze(-1)
        inputs = (noisy, t.flatten(), cond.repeat_interleave(k, dim=0))
        return inputs, target, weights, t

    def _chunk(
        self, rows: dict[str, torch.Tensor], seed: int, row_offset: int, start: int, stop: int
    ) -> torch.Tensor:
        """Embeddings of rows ``[start, stop)``: the mean over the row's ``K`` draws."""
        chunk = {key: value[start:stop] for key, value in rows.items()}
        k = self.timesteps_per_row
        inputs, target, weights, _ = self._denoising_inputs(chunk, seed, row_offset + start)
        try:
            per_draw = self.embedder(*inputs, actions=target, loss_inputs={"weight": weights / k})
        except NonFiniteEmbeddingError as err:  # name rows of the batch, not (row, draw) pairs
            bad = sorted({start + r // k for r in err.rows})
            n = rows[ACTION].shape[0]
            raise NonFiniteEmbeddingError(bad, len(bad), (start, stop), n) from None
        return per_draw.view(stop - start, k, -1).sum(dim=1)

    # ------------------------------------------------------------------------------------------
    # Likelihood

    @torch.no_grad()
    def elbo(self, batch: Mapping[str, Any], *, seed: int = 0, row_offset: int = 0) -> torch.Tensor:
        """Evidence lower bound of each row's action chunk, up to a policy-free constant.

        DDPM's bound ``log p(a | s) >= -sum_{t=0}^{T-1} w_t E||eps - eps_hat(x_t, t)||^2 + C(a)``
        with the scheduler's own schedule: ``w_t = beta_t / (2 alpha_t (1 - abar_{t-1}))``
        for ``t >= 1`` (the reverse variance ``sigma_t^2 = beta~_t``, DDPM's "fixed_small",
        which LeRobot's sampler uses), and ``w_0 = 1 / (2 alpha_0)`` for the last denoising
        step (``sigma_0^2 = beta_0``, since ``beta~_0 = 0``). ``C(a)`` (the prior term and the
        Gaussian constants) depends on the actions only, not on the policy or the task, so it
        cancels in the pool request's ``traj_loglik[i, c] - traj_loglik[i, own task]``. The sum
        over ``t`` is estimated on the row's ``K`` stratified draws (``T * mean_k``), the same
        draws as the embedding. For ``prediction_type="sample"``, ``eps_hat`` is the noise that
        the predicted chunk implies.

        It is a bound, not the likelihood: the gap (a KL divergence) is not the same for every
        task, the estimate is noisy (its high-noise terms have the largest weights), and it is
        in nats of a whole ``horizon``-step chunk. Temper it (the pool request's
        ``temperature``) and see :meth:`log_prob` for a per-step form.

        Returns
        -------
        torch.Tensor, shape (n,), float32
        """
        rows, n = self._rows(batch, seed, row_offset)
        out = torch.empty(n, dtype=torch.float32, device=self.device)
        k = self.timesteps_per_row
        weights_t = self._elbo_weights()
        for start in range(0, n, self.chunk_rows):
            stop = min(start + self.chunk_rows, n)
            chunk = {key: value[start:stop] for key, value in rows.items()}
            inputs, target, weights, t = self._denoising_inputs(chunk, seed, row_offset + start)
            predicted = self.embedder.model(*inputs)
            noisy, flat_t = inputs[0], inputs[1]
            if self.policy.config.prediction_type == "sample":
                abar = self.scheduler.alphas_cumprod.to(noisy)[flat_t].view(-1, 1, 1)
                predicted = (noisy - abar.sqrt() * predicted) / (1.0 - abar).sqrt()
                target = (noisy - abar.sqrt() * target) / (1.0 - abar).sqrt()
            # LeRobot's padding mask, as in the loss; a sum over the chunk, not a mean.
            valid = (weights > 0).to(noisy.dtype)
            err = (valid * (target - predicted) ** 2).sum(dim=(1, 2)).view(stop - start, k)
            terms = weights_t.to(err)[t] * err
            out[start:stop] = (-self.n_timesteps * terms.mean(dim=1)).float()
        return out

    def log_prob(
        self, batch: Mapping[str, Any], *, seed: int = 0, row_offset: int = 0
    ) -> torch.Tensor:
        """Per-step form of :meth:`elbo`: the chunk's bound divided by ``horizon``.

        A trajectory's frames have overlapping chunks (each action is in ``horizon`` of them),
        so summing this over the frames counts each action about once, as ``sum_t log pi(a_t |
        s_t, c)`` does.
        """
        return self.elbo(batch, seed=seed, row_offset=row_offset) / self.spec.chunk

    def _elbo_weights(self) -> torch.Tensor:
        betas = self.scheduler.betas.to(torch.float64)
        alphas = 1.0 - betas
        abar = torch.cumprod(alphas, dim=0)
        abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
        w = betas / (2.0 * alphas * (1.0 - abar_prev).clamp_min(1e-300))
        w[0] = 1.0 / (2.0 * alphas[0])
        return w.to(self.device)


def _stack_images(rows: dict[str, torch.Tensor], embedder: DiffusionEmbedder) -> dict:
    """Return the batch as ``DiffusionModel`` reads it: cameras under ``observation.images``."""
    config = embedder.policy.config
    batch = {key: value for key, value in rows.items() if key not in (ACTION, ACTION_IS_PAD)}
    if config.image_features:
        batch[OBS_IMAGES] = torch.stack([batch[key] for key in config.image_features], dim=-4)
    return batch
