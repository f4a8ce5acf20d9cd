"""LeRobot batches: the keys and per-row shapes a policy needs, checked before anything runs.

A LeRobot batch is the dict that a ``LeRobotDataset`` loader yields after the policy's own
pre-processor (``make_pre_post_processors(cfg, dataset_stats=...)``: renamed, batched, on the
device, normalised). Its keys are the policy's input features (``observation.state``,
``observation.environment_state``, ``observation.images.<camera>``) and, for a loss at the
demonstrated actions, ``action`` and ``action_is_pad``. :func:`policy_batch` checks every key
the policy needs (present, a tensor, floating point, the config's shape per row, one row count)
and returns the dict of just those keys, so the other entries a loader adds (``task``,
``index``, ``episode_index``, ...) never reach the policy or the embedder's row slicing.

Per-row shapes come from the config: ``feature.shape`` for each input (``(n_obs_steps,
*feature.shape)`` when the policy stacks observation steps, as Diffusion Policy does), and
``(chunk, action_dim)`` for ``action`` with ``(chunk,)`` for ``action_is_pad`` (ACT's
``chunk_size``, Diffusion's ``horizon``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["ACTION", "ACTION_IS_PAD", "BatchSpec", "policy_batch", "row_weights"]

ACTION = "action"
ACTION_IS_PAD = "action_is_pad"


@dataclass(frozen=True)
class BatchSpec:
    """What one policy reads from a batch: key -> per-row shape.

    Attributes
    ----------
    policy : str
        The policy's name, for messages (``"ACT"``, ``"Diffusion Policy"``).
    inputs : dict of str to tuple of int
        Each input feature's per-row shape.
    chunk : int
        Steps of the action chunk (ACT's ``chunk_size``, Diffusion's ``horizon``).
    action_dim : int
        Size of one action.
    """

    policy: str
    inputs: dict[str, tuple[int, ...]]
    chunk: int
    action_dim: int

    @property
    def action_shape(self) -> tuple[int, int]:
        """Per-row shape of ``action``: ``(chunk, action_dim)``."""
        return (self.chunk, self.action_dim)

    @classmethod
    def from_config(
        cls, policy: str, config: Any, *, obs_steps: int | None, chunk: int
    ) -> BatchSpec:
        """Read the inputs and the action size from a LeRobot ``PreTrainedConfig``.

        Parameters
        ----------
        policy : str
            The policy's name, for messages.
        config : lerobot.configs.policies.PreTrainedConfig
            The policy's config (``input_features``, ``action_feature``).
        obs_steps : int, optional
            Observation steps stacked per row (Diffusion's ``n_obs_steps``), or ``None`` for a
            policy that reads one observation (ACT).
        chunk : int
            Steps of the action chunk.
        """
        if config.action_feature is None:
            raise ValueError(f"the {policy} config has no 'action' output feature")
        prefix = () if obs_steps is None else (int(obs_steps),)
        inputs = {key: prefix + tuple(ft.shape) for key, ft in config.input_features.items()}
        return cls(policy, inputs, int(chunk), int(config.action_feature.shape[0]))


def _shape_error(spec: BatchSpec, key: str, expected: tuple[int, ...], got: torch.Tensor) -> str:
    want = ", ".join(["n", *map(str, expected)])
    return (
        f"batch[{key!r}] has shape {tuple(got.shape)}; {spec.policy} expects ({want}) (n rows of "
        f"{expected}, from its config)"
    )


def policy_batch(
    batch: Mapping[str, Any], spec: BatchSpec, *, need_action: bool
) -> tuple[dict[str, torch.Tensor], int]:
    """Check a LeRobot batch against what the policy reads and return just those keys.

    Parameters
    ----------
    batch : mapping of str to tensors
        The batch after LeRobot's pre-processor.
    spec : BatchSpec
        The policy's keys and per-row shapes.
    need_action : bool
        Whether ``action`` is required (a loss at the demonstrated actions). When present,
        ``action`` and ``action_is_pad`` are checked and kept either way.

    Returns
    -------
    dict of str to torch.Tensor
        The policy's input keys, plus ``action`` / ``action_is_pad`` when present.
    int
        The number of rows n.

    Raises
    ------
    TypeError
        If ``batch`` is not a mapping or a value is not a torch tensor.
    ValueError
        Naming the key: missing, the wrong shape (expected and given), not floating point, or
        a row count that differs from the other keys'.
    """
    if not isinstance(batch, Mapping):
        raise TypeError(
            f"batch must be a dict of LeRobot features (after the policy's pre-processor); got "
            f"{type(batch).__name__}"
        )
    wanted: dict[str, tuple[int, ...]] = dict(spec.inputs)
    if need_action or ACTION in batch:
        wanted[ACTION] = spec.action_shape
    missing = [key for key in wanted if key not in batch]
    if missing:
        needed = "the demonstrated actions and " if need_action else ""
        raise ValueError(
            f"batch is missing {missing}; {spec.policy} needs {needed}its input features "
            f"{list(spec.inputs)} (keys present: {sorted(batch)})"
        )
    out: dict[str, torch.Tensor] = {}
    rows: tuple[str, int] | None = None
    for key, expected in wanted.items():
        value = batch[key]
        if not isinstance(value, torch.Tensor):
            raise TypeError(
                f"batch[{key!r}] must be a torch.Tensor; got {type(value).__name__} (run the "
                "policy's pre-processor, which converts and normalises the batch)"
            )
        if value.dim() != len(expected) + 1 or tuple(value.shape[1:]) != expected:
            raise ValueError(_shape_error(spec, key, expected, value))
        if not value.is_floating_point():
            raise ValueError(
                f"batch[{key!r}] has dtype {value.dtype}; {spec.policy} needs floating point "
                "(the policy's pre-processor normalises it to float32)"
            )
        if rows is None:
            rows = (key, int(value.shape[0]))
        elif value.shape[0] != rows[1]:
            raise ValueError(
                f"batch[{key!r}] has {value.shape[0]} rows but batch[{rows[0]!r}] has {rows[1]}: "
                "every key holds one row per state"
            )
        out[key] = value
    assert rows is not None  # spec.inputs is never empty (LeRobot validates its features)
    if ACTION_IS_PAD in batch:
        pad = batch[ACTION_IS_PAD]
        expected_pad = (rows[1], spec.chunk)
        if not isinstance(pad, torch.Tensor) or pad.dtype != torch.bool:
            raise TypeError(
                f"batch[{ACTION_IS_PAD!r}] must be a bool tensor of shape {expected_pad}; got "
                f"{pad.dtype if isinstance(pad, torch.Tensor) else type(pad).__name__}"
            )
        if tuple(pad.shape) != expected_pad:
            raise ValueError(
                f"batch[{ACTION_IS_PAD!r}] has shape {tuple(pad.shape)}; {spec.policy} expects "
                f"{expected_pad} (n rows of its {spec.chunk}-step action chunk)"
            )
        out[ACTION_IS_PAD] = pad
    return out, rows[1]


def row_weights(
    pad: torch.Tensor | None, n: int, spec: BatchSpec, *, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """Weight of each step of each row's chunk in a LeRobot masked mean, shape ``(n, chunk)``.

    LeRobot's ACT and Diffusion losses are ``sum(err * valid) / (n_valid * action_dim)`` over a
    batch; on a batch of one row that is each valid step's error divided by the row's own
    number of valid elements (``clamp_min(1)``: a fully padded row has loss 0). These weights,
    applied per element and summed, give exactly that per-row loss.

    Parameters
    ----------
    pad : torch.Tensor, shape (n, chunk), bool, optional
        ``action_is_pad`` (True = padding); ``None``: every step is valid.
    n : int
        Rows.
    spec : BatchSpec
        The chunk length and action size.
    dtype, device
        Of the result.
    """
    if pad is None:
        valid = torch.ones(n, spec.chunk, dtype=dtype, device=device)
    else:
        valid = (~pad).to(dtype)
    count = valid.sum(dim=1, keepdim=True) * spec.action_dim
    return valid / count.clamp_min(1.0)
