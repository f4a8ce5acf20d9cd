"""The policy's last layer: find it in the model, capture its input and output in one forward.

The embedder never differentiates through the torso. The model runs under
:func:`torch.no_grad`; a forward hook on the head records the head's input ``x`` and replaces
its output by a detached copy ``z`` that requires grad, and turns grad mode on for the rest of
the forward. So the only autograd graph built is the (usually tiny) part of the model after the
head (a split into mean and log std, a squashing, a concatenation with a log-std parameter),
from which one batched backward gives the loss's gradient w.r.t. ``z`` for every row at once.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any

import torch
from torch import nn

__all__ = ["HeadCapture", "resolve_head"]


def resolve_head(model: nn.Module, head: nn.Module | str) -> tuple[nn.Module, str]:
    """Return the head module and its dotted name in ``model``.

    Raises
    ------
    TypeError
        If ``model`` is not an ``nn.Module`` or ``head`` neither a module nor a string.
    ValueError
        If the head is not a submodule of ``model``, has no parameters, or has parameters not
        yet initialised (a lazy module before its first forward) or on several devices.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module; got {type(model).__name__}")
    if isinstance(head, str):
        try:
            module = model.get_submodule(head)
        except AttributeError:
            raise ValueError(
                f"model has no submodule {head!r}; its parameterised layers are: "
                f"{_layer_names(model)}"
            ) from None
        name = head
    elif isinstance(head, nn.Module):
        module = head
        found = [n for n, m in model.named_modules() if m is head]
        if not found:
            raise ValueError(
                f"head ({type(head).__name__}) is not a submodule of model; pass the layer "
                f"itself or its dotted name, one of: {_layer_names(model)}"
            )
        name = found[0] or "<model>"
    else:
        raise TypeError(
            f"head must be an nn.Module of model or its dotted name; got {type(head).__name__}"
        )
    params = list(module.parameters())
    if not params:
        raise ValueError(
            f"head {name!r} ({type(module).__name__}) has no parameters: the embedding is the "
            "gradient w.r.t. the last layer's parameters"
        )
    if any(isinstance(p, nn.parameter.UninitializedParameter) for p in params):
        raise ValueError(
            f"head {name!r} is a lazy module whose parameters are not initialised yet; run "
            "one forward pass of the model first"
        )
    devices = {p.device for p in params}
    if len(devices) > 1:
        raise ValueError(
            f"head {name!r} has parameters on several devices: {sorted(map(str, devices))}"
        )
    return module, name


def _layer_names(model: nn.Module) -> list[str]:
    return [
        n for n, m in model.named_modules() if n and any(True for _ in m.parameters(recurse=False))
    ][:20]


class HeadCapture:
    """Context manager: hooks on the head for the duration of one forward.

    Attributes
    ----------
    input : torch.Tensor
        The head's input ``x`` (detached), shape ``(n, ...)``.
    output : torch.Tensor
        The head's output ``z``, detached and requiring grad (a leaf), which the rest of the
        model sees instead of the original.
    """

    def __init__(self, head: nn.Module, name: str, *, grad_after: bool) -> None:
        self.head = head
        self.name = name
        self.grad_after = grad_after
        self.calls = 0
        self.input: torch.Tensor | None = None
        self.output: torch.Tensor | None = None
        self._handles: list[Any] = []

    def __enter__(self) -> HeadCapture:
        """Register the hooks."""
        self._handles = [
            self.head.register_forward_pre_hook(self._before),
            self.head.register_forward_hook(self._after),
        ]
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Remove the hooks."""
        for handle in self._handles:
            handle.remove()
        self._handles = []

    def _before(self, module: nn.Module, args: tuple[Any, ...]) -> None:
        self.calls += 1
        if self.calls > 1:
            raise ValueError(
                f"head {self.name!r} was called more than once in one forward of the model; the "
                "embedder needs a last layer applied once per batch (stack the inputs of a "
                "layer shared across steps into one call, or embed another layer)"
            )
        if len(args) != 1 or not isinstance(args[0], torch.Tensor):
            raise ValueError(
                f"head {self.name!r} must take one tensor input; it was called with {len(args)} "
                "positional arguments"
            )

    def _after(self, module: nn.Module, args: tuple[Any, ...], output: Any) -> torch.Tensor:
        if not isinstance(output, torch.Tensor):
            raise ValueError(
                f"head {self.name!r} must return one tensor; it returned {type(output).__name__}"
            )
        self.input = args[0].detach()
        # Grad mode on from here to the end of the forward: the graph after the head only.
        torch.set_grad_enabled(self.grad_after)
        self.output = output.detach().requires_grad_(self.grad_after)
        return self.output

    def result(self, rows: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(input, output)`` after the forward, checking that the head ran on the rows."""
        if self.input is None or self.output is None:
            raise ValueError(
                f"head {self.name!r} was not called by the model's forward: pass the layer "
                "whose output the model's prediction is computed from"
            )
        for what, t in (("input", self.input), ("output", self.output)):
            if t.dim() == 0 or t.shape[0] != rows:
                raise ValueError(
                    f"head {self.name!r} {what} has shape {tuple(t.shape)}; the embedder needs "
                    f"one row per state on dim 0 ({rows} rows)"
                )
        return self.input, self.output
