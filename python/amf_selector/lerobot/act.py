"""AMF-NN embeddings and action log-likelihoods of a LeRobot ACT policy (``ACTPolicy``).

ACT predicts a chunk of ``chunk_size`` actions per state; its last layer is
``model.action_head``, an ``nn.Linear(dim_model, action_dim)`` applied to each of the decoder's
``chunk_size`` outputs. Its training loss (``ACTPolicy.forward``) is the masked L1

    l1(s) = sum_{t valid, j} |a_tj - a_hat_tj(s)| / (n_valid(s) * action_dim)

over the demonstrated chunk (``action_is_pad`` marks the steps past the episode's end), plus a
KL term on the VAE latent in training mode. :class:`ACTEmbedder` embeds a state by the gradient
of ``l1`` w.r.t. ``model.action_head`` with the latent fixed at its eval value (zero: the policy
must be in ``eval()`` mode, which also turns dropout off), through the real
``ACTPolicy.predict_action_chunk``. So:

* ``label="demo"``: exactly the per-sample gradient of ACT's own reconstruction loss, i.e. of
  ``policy.forward(row)[0]`` on a batch of that one row (tested against that, through autograd);
* ``label="expected"`` (the default, for targets and candidates: deterministic): the Fisher
  form of the Laplace likelihood that the L1 loss is, ``|coefficient| = 1`` per valid element,
  weighted like ``l1``; for a Linear head that is the decoder's features per step, repeated per
  action dimension;
* ``label="sampled"``: the gradient at one chunk drawn from that Laplace around ACT's own
  prediction (noise seeded per row).

The three share one scale (per element, the coefficient's magnitude is 1 in all of them), so
``demo`` conditioning rows and ``expected`` targets can go into one request. The L1 loss is the
negative log-likelihood of a Laplace distribution ``Laplace(a_hat, b)`` up to the factor ``b``
and a constant; ``b`` does not change the embeddings (only their common scale, which the
selector's ``normalize`` removes) and enters only :meth:`ACTEmbedder.log_prob`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from amf_selector.torch import L1, ChunkCopy, Embedder

from .batch import ACTION, ACTION_IS_PAD, BatchSpec, policy_batch, row_weights

__all__ = ["ACTEmbedder", "laplace_scale"]

_HEAD = "policy.model.action_head"


class _PredictedChunk(nn.Module):
    """ACT's own inference path on a LeRobot batch: ``policy.predict_action_chunk(batch)``."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Return the predicted chunk, shape ``(n, chunk_size, action_dim)``."""
        return self.policy.predict_action_chunk(batch)


def _check_act(policy: Any) -> None:
    from lerobot.policies.act.modeling_act import ACTPolicy

    if not isinstance(policy, ACTPolicy):
        raise TypeError(f"policy must be a lerobot ACTPolicy; got {type(policy).__name__}")
    if policy.training:
        raise ValueError(
            "the ACT policy is in training mode, where it samples its VAE latent and applies "
            "dropout, so its embeddings would be random: call policy.eval() first (the latent "
            "is then fixed at zero, its eval value)"
        )


class ACTEmbedder:
    """Per-state embeddings of an ACT policy: gradients of its L1 loss w.r.t. ``action_head``.

    Parameters
    ----------
    policy : lerobot.policies.act.modeling_act.ACTPolicy
        The policy, in ``eval()`` mode (checked at every call).
    label : {"expected", "sampled", "demo"}, optional
        Where the loss is taken (module docstring); default ``"expected"``. ``demo`` needs
        ``action`` in the batch.
    chunk_rows : int, optional
        Rows per forward (default 256).

    Attributes
    ----------
    embedder : amf_selector.torch.Embedder
        The generic embedder on ``policy.predict_action_chunk`` with head
        ``policy.model.action_head`` and ``L1(reduction="sum")`` under per-element weights
        ``valid / (n_valid * action_dim)`` (ACT's masked mean on a one-row batch).
    spec : amf_selector.lerobot.batch.BatchSpec
        The keys and per-row shapes ACT reads.

    Examples
    --------
    >>> policy = ACTPolicy(cfg).eval()                                   # doctest: +SKIP
    >>> preprocess, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    >>> targets = ACTEmbedder(policy)                                    # label="expected"
    >>> demos = ACTEmbedder(policy, label="demo")
    >>> with client.loan(n_targets=N, ..., dim=targets.dim()) as req:
    ...     targets.write(preprocess(target_frames), out=req.targets)
    ...     demos.write(preprocess(demo_frames), out=req.conditioning)
    """

    def __init__(self, policy: nn.Module, *, label: str = "expected", chunk_rows: int = 256):
        _check_act(policy)
        self.policy = policy
        config = policy.config
        self.spec = BatchSpec.from_config("ACT", config, obs_steps=None, chunk=config.chunk_size)
        self.embedder = Embedder(
            _PredictedChunk(policy),
            _HEAD,
            loss=L1(reduction="sum"),
            label=label,
            chunk_rows=chunk_rows,
        )

    @property
    def label(self) -> str:
        """The label: ``expected``, ``sampled`` or ``demo``."""
        return self.embedder.label

    def dim(self) -> int:
        """Embedding width: ``action_dim * (dim_model + 1)``."""
        return self.embedder.dim()

    def _arguments(self, batch: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], dict]:
        _check_act(self.policy)
        rows, n = policy_batch(batch, self.spec, need_action=self.label == "demo")
        head = self.embedder.head
        weights = row_weights(
            rows.get(ACTION_IS_PAD),
            n,
            self.spec,
            dtype=head.weight.dtype,
            device=head.weight.device,
        )
        inputs = {k: v for k, v in rows.items() if k not in (ACTION, ACTION_IS_PAD)}
        extra: dict[str, Any] = {"mask": weights}
        if self.label == "demo":
            extra["actions"] = rows[ACTION]
        return inputs, extra

    def __call__(
        self, batch: Mapping[str, Any], *, seed: int | None = None, row_offset: int = 0
    ) -> torch.Tensor:
        """Embed a LeRobot batch (after the policy's pre-processor).

        Parameters
        ----------
        batch : mapping of str to torch.Tensor
            ACT's input features, each ``(n, *feature.shape)``; ``action`` ``(n, chunk_size,
            action_dim)`` for ``demo``; ``action_is_pad`` ``(n, chunk_size)`` (optional: every
            step counts without it). Other keys are ignored.
        seed : int, optional
            Seed of the ``sampled`` label's noise (required for it).
        row_offset : int, optional
            Global index of row 0 (``sampled`` noise), so splitting a batch changes nothing.

        Returns
        -------
        torch.Tensor, shape (n, dim()), float32, on the policy's device
        """
        inputs, extra = self._arguments(batch)
        return self.embedder(inputs, seed=seed, row_offset=row_offset, **extra)

    def write(
        self,
        batch: Mapping[str, Any],
        *,
        out: np.ndarray,
        seed: int | None = None,
        row_offset: int = 0,
        copy: ChunkCopy | None = None,
    ) -> np.ndarray:
        """Embed a batch chunk by chunk into ``out`` (a loan's view); see :meth:`__call__`.

        The batch and ``out`` are checked before anything is computed or written.
        """
        inputs, extra = self._arguments(batch)
        return self.embedder.write(
            inputs, out=out, seed=seed, row_offset=row_offset, copy=copy, **extra
        )

    @torch.no_grad()
    def log_prob(self, batch: Mapping[str, Any], *, scale: float, steps: int = 1) -> torch.Tensor:
        """Laplace log-likelihood of each row's demonstrated actions under ACT's prediction.

        ``log pi(a | s) = sum_{t < steps, valid} sum_j -(|a_tj - a_hat_tj| / b + log(2 b))``:
        the likelihood of which ACT's L1 loss is the negative log (up to ``b`` and a constant).
        With ``steps=1`` it is the log-likelihood of the action taken at the row's own state
        (the first action of its chunk), so summing it over a trajectory's frames gives the
        ``sum_t log pi(a_t | s_t, c)`` of a pool request's ``traj_loglik``.

        Parameters
        ----------
        batch : mapping of str to torch.Tensor
            As for :meth:`__call__`, with ``action`` (and optionally ``action_is_pad``).
        scale : float
            The Laplace scale ``b`` (> 0), in the normalised action units the policy predicts
            in; :func:`laplace_scale` gives its maximum-likelihood value on held-out frames. It
            acts as a temperature: log-likelihood differences between tasks scale with ``1/b``.
        steps : int, optional
            Leading steps of each chunk that count (default 1; e.g. ``n_action_steps`` when the
            rows are the query states of open-loop chunk execution).

        Returns
        -------
        torch.Tensor, shape (n,), float32
        """
        if not 1 <= int(steps) <= self.spec.chunk:
            raise ValueError(f"steps must be in [1, {self.spec.chunk}] (chunk_size); got {steps}")
        _check_act(self.policy)
        rows, n = policy_batch(batch, self.spec, need_action=True)
        laplace = L1(scale=float(scale))
        out = torch.empty(n, dtype=torch.float32, device=self.embedder.device)
        for start in range(0, n, self.embedder.chunk_rows):
            chunk = {k: v[start : start + self.embedder.chunk_rows] for k, v in rows.items()}
            inputs = {k: v for k, v in chunk.items() if k not in (ACTION, ACTION_IS_PAD)}
            predicted = self.policy.predict_action_chunk(inputs)[:, :steps]
            pad = chunk.get(ACTION_IS_PAD)
            mask = None if pad is None else ~pad[:, :steps]
            logp = laplace.log_prob(predicted, chunk[ACTION][:, :steps], mask)
            out[start : start + predicted.shape[0]] = logp
        return out


@torch.no_grad()
def laplace_scale(
    policy: nn.Module, batch: Mapping[str, Any], *, steps: int | None = None
) -> float:
    """Maximum-likelihood Laplace scale ``b`` of ACT's actions: its mean absolute error.

    For a Laplace distribution around ACT's predictions the maximum-likelihood scale is the
    mean absolute residual over the valid elements, i.e. ACT's own L1 loss in eval mode
    (``policy.forward(batch)`` reports it as ``l1_loss``) restricted to the leading ``steps``.
    Use frames the policy was not trained on.

    Parameters
    ----------
    policy : ACTPolicy
        In ``eval()`` mode.
    batch : mapping of str to torch.Tensor
        With ``action`` (and optionally ``action_is_pad``), after the pre-processor.
    steps : int, optional
        Leading steps of each chunk (default: all ``chunk_size``; use the same ``steps`` as
        :meth:`ACTEmbedder.log_prob`).
    """
    _check_act(policy)
    spec = BatchSpec.from_config(
        "ACT", policy.config, obs_steps=None, chunk=policy.config.chunk_size
    )
    rows, _ = policy_batch(batch, spec, need_action=True)
    steps = spec.chunk if steps is None else int(steps)
    inputs = {k: v for k, v in rows.items() if k not in (ACTION, ACTION_IS_PAD)}
    residual = (policy.predict_action_chunk(inputs) - rows[ACTION])[:, :steps].abs()
    valid = torch.ones(residual.shape[:2], dtype=torch.bool, device=residual.device)
    if ACTION_IS_PAD in rows:
        valid = ~rows[ACTION_IS_PAD][:, :steps]
    count = int(valid.sum()) * spec.action_dim
    if count == 0:
        raise ValueError("every step of the batch is padding: no residual to fit the scale on")
    b = float((residual * valid.unsqueeze(-1)).sum()) / count
    if not b > 0.0:
        raise ValueError(f"the mean absolute residual is {b}: the scale must be positive")
    return b
