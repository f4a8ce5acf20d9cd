"""Per-sample loss gradients w.r.t. chosen parameters, within a memory bound, sketched or not.

``Embedder(params=...)`` beyond the last layer differentiates the loss of every row w.r.t.
parameters deep in the network, so the hook-and-closed-form of :mod:`~amf_selector.torch.head`
does not apply. Per chunk of rows:

1. one batched forward under ``torch.no_grad`` gives the prediction, from which the loss's
   per-element coefficients (the label, the reduction and the mask; exactly those of the
   last-layer path) are fixed: row i's surrogate is ``sum(c_i * term_i(theta))``, whose
   gradient is the loss gradient at the label (``demo``, ``sampled``) or the Fisher vjp
   (``expected``); a callable loss is differentiated as it is;
2. the per-sample gradients of the surrogates w.r.t. the chosen parameters, ``r`` rows and one
   parameter group at a time: ``torch.func.vmap(grad(...))`` of ``functional_call(model)``
   (``method="vmap_grad"``, the default), or one forward and ``torch.autograd.grad`` per row
   (``method="loop"``: any model, e.g. one that calls ``.item()`` or branches on values);
3. each parameter's block of gradients ``(r, numel)`` is sketched into the rows' k columns
   (:class:`~amf_selector.torch.sketch.CountSketch`) or, unsketched, copied into its columns.

**The memory bound.** With ``B = max_grad_bytes`` and ``s`` the parameters' item size, at most
``s * r * P_g <= B`` bytes of per-sample gradients exist at once (``P_g``: the elements of one
group). :func:`plan_gradients` takes ``r = min(chunk_rows, B // (s * D))`` rows with all D
chosen elements in one group when one row's whole gradient fits in B, otherwise ``r = 1`` and
groups packed in parameter order with ``s * P_g <= B`` (one more forward and backward per
extra group); a
single parameter whose one-row gradient exceeds B is an error naming it. Besides that: the
chunk's rows (``chunk_rows * d * 4`` bytes, d = k or D), the sketch tables (5 bytes per chosen
element) and the model's activations for r rows.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from .batch import map_tensors
from .losses import CallableLoss, Loss
from .params import Selection
from .sketch import CountSketch

__all__ = ["GRAD_METHODS", "GradPlan", "ParamGradients", "plan_gradients"]

#: How per-sample gradients of chosen parameters are computed.
GRAD_METHODS: tuple[str, ...] = ("vmap_grad", "loop")


@dataclass(frozen=True)
class GradPlan:
    """How a chunk's per-sample gradients are split to stay within ``max_grad_bytes``.

    Attributes
    ----------
    rows : int
        r, rows whose gradients are computed at once.
    groups : tuple of tuple of int
        Indices (into the selection's parameters) of each group, differentiated together.
    max_grad_bytes : int
        The bound B.
    itemsize : int
        Bytes per gradient element.
    largest_group : int
        Elements of the largest group.
    """

    rows: int
    groups: tuple[tuple[int, ...], ...]
    max_grad_bytes: int
    itemsize: int
    largest_group: int

    @property
    def peak_bytes(self) -> int:
        """Bytes of per-sample gradients held at once: ``itemsize * rows * largest_group``."""
        return self.itemsize * self.rows * self.largest_group


def plan_gradients(
    names: tuple[str, ...],
    numels: tuple[int, ...],
    itemsize: int,
    max_grad_bytes: int,
    chunk_rows: int,
) -> GradPlan:
    """Choose r and the parameter groups (module docstring: the memory bound).

    Raises
    ------
    ValueError
        If one parameter's gradient for a single row exceeds ``max_grad_bytes``.
    """
    bound = int(max_grad_bytes)
    total = sum(numels)
    if itemsize * total <= bound:
        rows = max(1, min(chunk_rows, bound // (itemsize * max(total, 1))))
        return GradPlan(rows, (tuple(range(len(numels))),), bound, itemsize, total)
    groups: list[tuple[int, ...]] = []
    current: list[int] = []
    size = 0
    for i, numel in enumerate(numels):
        if itemsize * numel > bound:
            raise ValueError(
                f"max_grad_bytes={bound:,} is less than one row's gradient of parameter "
                f"{names[i]!r} ({numel:,} elements x {itemsize} bytes = {itemsize * numel:,}); "
                f"raise max_grad_bytes to at least {itemsize * numel:,}"
            )
        if current and itemsize * (size + numel) > bound:
            groups.append(tuple(current))
            current, size = [], 0
        current.append(i)
        size += numel
    groups.append(tuple(current))
    largest = max(sum(numels[i] for i in g) for g in groups)
    return GradPlan(1, tuple(groups), bound, itemsize, largest)


class ParamGradients:
    """Rows of per-sample gradients (or their sketch) of chosen parameters of a model.

    Parameters
    ----------
    model : torch.nn.Module
        The policy.
    selection : Selection
        The chosen parameters.
    loss : loss object
        A named loss (its coefficients come from ``coefficients``) or a
        :class:`~amf_selector.torch.CallableLoss`.
    prediction : callable
        ``prediction(returned, head_output) -> prediction``: what the loss sees.
    head : torch.nn.Module or None
        The head, when the loss sees its output (``output="head"``), else None.
    coefficients : callable
        ``coefficients(prediction, rows) -> (terms, weighted coefficients)`` of a named loss
        (the embedder's, so both paths share the label's arithmetic).
    method : {"vmap_grad", "loop"}
        How per-sample gradients are computed.
    plan : GradPlan
        Rows and parameter groups per step.
    sketch : CountSketch or None
        The sketch (None: exact rows of width D).
    """

    def __init__(
        self,
        model: nn.Module,
        selection: Selection,
        loss: Loss,
        prediction: Callable[[Any, Any], Any],
        head: nn.Module | None,
        coefficients: Callable[[Any, Any], tuple[list[torch.Tensor], list[torch.Tensor]]],
        method: str,
        plan: GradPlan,
        sketch: CountSketch | None,
    ) -> None:
        self.model = model
        self.selection = selection
        self.loss = loss
        self.prediction = prediction
        self.head = head
        self.coefficients = coefficients
        self.method = method
        self.plan = plan
        self.sketch = sketch
        self.largest_block_bytes = 0  # the largest per-sample gradient block formed so far

    @property
    def dim(self) -> int:
        """Row width: k when sketched, else D."""
        return self.sketch.k if self.sketch is not None else self.selection.n_parameters

    def embed(self, rows: Any) -> torch.Tensor:
        """Return the float32 rows ``(n, dim)`` of one chunk (a ``_Rows`` of the embedder)."""
        n = rows.n
        params = self.selection.tensors
        device = params[0].device
        dtype = params[0].dtype if params[0].is_floating_point() else torch.float32
        payload = map_tensors(
            (rows.inputs, rows.kw_inputs, rows.actions, rows.loss_inputs),
            lambda t: t.clone() if t.is_inference() else t,  # autograd cannot save those
        )
        weights: list[torch.Tensor] = []
        if not isinstance(self.loss, CallableLoss):
            with torch.no_grad(), self._head() as head_out:
                returned = self.model(*payload[0], **payload[1])
                prediction = self.prediction(returned, head_out())
            weights = [w.detach() for w in self.coefficients(prediction, rows)[1]]
        out = torch.zeros(n, self.dim, dtype=dtype, device=device)
        flat: list[torch.Tensor] = []
        map_tensors((payload, weights), flat.append)
        step = self.plan.rows
        for start in range(0, n, step):
            stop = min(start + step, n)
            values = [t[start:stop] for t in flat]
            for group in self.plan.groups:
                for index, block in self._blocks(group, (payload, weights), values):
                    self._sink(out[start:stop], index, block.reshape(stop - start, -1))
        return out.to(torch.float32)

    # ------------------------------------------------------------------------------------------

    def _head(self) -> _HeadOutput:
        return _HeadOutput(self.head)

    def _row_loss(self, skeleton: Any) -> Callable[[dict[str, torch.Tensor], list], torch.Tensor]:
        """Return one row's scalar surrogate as a function of the chosen parameters."""
        model, loss = self.model, self.loss

        def row_loss(chosen: dict[str, torch.Tensor], values: list[torch.Tensor]) -> torch.Tensor:
            it = iter(values)
            payload, weights = map_tensors(skeleton, lambda _t: next(it).unsqueeze(0))
            inputs, kw_inputs, actions, loss_inputs = payload
            with self._head() as head_out:
                returned = functional_call(model, chosen, tuple(inputs), dict(kw_inputs))
                prediction = self.prediction(returned, head_out())
            if isinstance(loss, CallableLoss):
                return loss.per_sample(prediction, actions, loss_inputs, 1).sum()
            terms = loss.terms(prediction)
            return sum((w * t).sum() for w, t in zip(weights, terms, strict=True))

        return row_loss

    def _blocks(
        self, group: tuple[int, ...], skeleton: Any, values: list[torch.Tensor]
    ) -> Iterator[tuple[int, torch.Tensor]]:
        """Yield ``(parameter index, per-sample gradients (r, *shape))`` of one group."""
        sel = self.selection
        row_loss = self._row_loss(skeleton)
        if self.method == "vmap_grad":
            chosen = {sel.names[i]: sel.tensors[i].detach() for i in group}
            try:
                # Outside no_grad, the model's own parameters would be recorded by autograd
                # too; torch.func.grad ignores the outer no_grad and differentiates `chosen`.
                with torch.no_grad():
                    grads = vmap(grad(row_loss), in_dims=(None, 0))(chosen, values)
            except RuntimeError as err:
                raise RuntimeError(
                    f"vmap(grad) over the model failed: {err}. A model that calls .item(), "
                    "draws random numbers or branches on tensor values inside its forward "
                    "needs Embedder(method='loop') (one autograd.grad per row)"
                ) from err
            for i in group:
                yield i, grads[sel.names[i]]
            return
        # One autograd.grad per row: every parameter detached (a view, no copy), the group's
        # as fresh leaves, so autograd records only what the group's gradient needs.
        frozen = {name: p.detach() for name, p in self.model.named_parameters()}
        per_row: dict[int, list[torch.Tensor]] = {i: [] for i in group}
        for row in range(values[0].shape[0]):
            leaves = {sel.names[i]: sel.tensors[i].detach().requires_grad_(True) for i in group}
            with torch.enable_grad():
                value = row_loss({**frozen, **leaves}, [v[row] for v in values])
                grads_row = torch.autograd.grad(value, list(leaves.values()), allow_unused=True)
            for i, g in zip(group, grads_row, strict=True):
                per_row[i].append(torch.zeros_like(sel.tensors[i]) if g is None else g)
        for i in group:
            yield i, torch.stack(per_row[i])

    def _sink(self, out: torch.Tensor, index: int, block: torch.Tensor) -> None:
        """Sketch one parameter's block into ``out`` or copy it into its columns."""
        self.largest_block_bytes = max(
            self.largest_block_bytes, block.numel() * block.element_size()
        )
        offset = self.selection.offsets[index]
        if self.sketch is not None:
            self.sketch.add_(out, block.contiguous(), offset)
        else:
            out[:, offset : offset + block.shape[1]] = block


class _HeadOutput:
    """Context: a forward hook on the head keeps its output (when the loss sees it)."""

    def __init__(self, head: nn.Module | None) -> None:
        self.head = head
        self.output: Any = None
        self._handle: Any = None

    def _keep(self, module: nn.Module, args: Any, output: Any) -> None:
        self.output = output

    def __enter__(self) -> Callable[[], Any]:
        if self.head is not None:
            self._handle = self.head.register_forward_hook(self._keep)
        return lambda: self.output

    def __exit__(self, *exc: object) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None
