"""Per-state AMF-NN embeddings of any torch policy: loss gradients w.r.t. its last layer.

AMF-NN ranks tasks with the kernel ``k(x, x') = prior_var * phi(x) . phi(x')`` where ``phi(x)``
is the gradient of the behavioural-cloning loss at state ``x`` (a state paired with a task)
w.r.t. the parameters of the policy's last layer (docs/design.md#embeddings-amf-nn).
:class:`Embedder` computes ``phi`` for a batch:

1. one batched forward of the model under ``torch.no_grad`` with a hook on the head
   (:mod:`~amf_selector.torch.head`), which records the head's input ``x`` and output ``z``;
2. the loss's per-element coefficients of the prediction for the label
   (:mod:`~amf_selector.torch.losses`), and one batched backward from the prediction to ``z``:
   the output gradient ``g`` of every row at once (rows are independent, so the gradient of the
   summed loss w.r.t. row i of ``z`` is row i's own gradient);
3. the gradient w.r.t. the head's parameters from ``(x, g)``: in closed form for an
   ``nn.Linear`` head (weight gradient ``g ⊗ x``, bias gradient ``g``, summed over any extra
   axes such as the steps of an action chunk), or by ``torch.func.vmap(grad)`` of
   ``<g_i, head(params, x_i)>`` for any other head (a convolution, a layer with a nonlinearity
   inside), which is the same chain rule without the closed form.

Layout of a loss-gradient embedding: the head's parameters in ``head.named_parameters()``
order, each flattened row-major; for ``nn.Linear`` that is ``weight`` (``[out, in]``, so column
``o * in + i`` is ``g_o * x_i``) then ``bias`` (``g_o``). The kernel does not depend on the order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from .batch import check_device, count_rows, slice_rows
from .chunks import ChunkCopy, HostCopy, TensorCopy, check_out, write_chunks
from .head import HeadCapture, resolve_head
from .losses import LABELS, CallableLoss, Loss, element_weights, resolve_loss
from .noise import row_noise

__all__ = ["EMBEDDINGS", "METHODS", "Embedder", "NonFiniteEmbeddingError"]

EmbeddingKind = Literal["loss_gradient", "features", "output_gradient"]
#: Kinds of embedding (the JAX side's names).
EMBEDDINGS: tuple[str, ...] = ("loss_gradient", "features", "output_gradient")
#: How a loss gradient is computed.
METHODS: tuple[str, ...] = ("auto", "closed_form", "vmap_grad")
#: Non-finite rows named in an error message.
_ROWS_SHOWN = 8


class NonFiniteEmbeddingError(ValueError):
    """Some embedding rows hold NaN or infinity; nothing of them was copied.

    Attributes
    ----------
    rows : list of int
        The first few offending rows (indices into the batch passed).
    count : int
        How many rows of the chunk are non-finite.
    chunk : tuple of int
        The rows ``[start, stop)`` that were checked (later rows were not computed).
    """

    def __init__(self, rows: list[int], count: int, chunk: tuple[int, int], n: int) -> None:
        self.rows = rows
        self.count = count
        self.chunk = chunk
        more = ", ..." if count > len(rows) else ""
        scope = (
            "" if chunk == (0, n) else f" of rows [{chunk[0]}, {chunk[1]}) (later rows unchecked)"
        )
        super().__init__(
            f"{count} embedding row(s){scope} are not finite (NaN or inf): rows "
            f"{', '.join(map(str, rows))}{more}; check the inputs of those states and the "
            "model's outputs (e.g. a log std overflowing)"
        )


class Embedder:
    """Per-state embeddings of a torch policy: the loss gradient w.r.t. its last layer.

    Parameters
    ----------
    model : torch.nn.Module
        The policy. ``embedder(*inputs, **kw_inputs)`` calls ``model(*inputs, **kw_inputs)``
        on a batch (every tensor in the inputs, also inside dicts, lists and tuples, has one
        row per state on dim 0; other values are passed unchanged). Rows must be independent
        (put the model in ``eval()`` mode: the embedder does not change it).
    head : torch.nn.Module or str
        The last layer (a submodule of ``model``, called once per forward) or its dotted name
        (``"4"`` in an ``nn.Sequential``, ``"model.action_head"``).
    loss : str, loss object or callable, optional
        ``"gaussian_nll"`` (default), ``"mse"``, ``"l1"``, an instance of
        :class:`~amf_selector.torch.GaussianNLL`, :class:`~amf_selector.torch.MSE` or
        :class:`~amf_selector.torch.L1` (layout, scale, reduction), or a callable
        ``loss(prediction, actions, **loss_inputs) -> Tensor[n]`` returning each row's loss.
    label : {"expected", "sampled", "demo"}, optional
        Where the loss is taken (see :mod:`~amf_selector.torch.losses`). Default
        ``"expected"`` (deterministic Fisher form) for named losses; a callable loss is always
        ``"demo"`` (the loss at the targets it is given).
    embedding : {"loss_gradient", "features", "output_gradient"}, optional
        ``loss_gradient`` (default): the gradient w.r.t. the head's parameters;
        ``features``: the head's input ``x``, flattened; ``output_gradient``: the gradient
        w.r.t. the head's output ``z``, flattened.
    method : {"auto", "closed_form", "vmap_grad"}, optional
        ``auto`` (default): the closed form for ``nn.Linear`` heads, ``torch.func.vmap(grad)``
        for others; ``vmap_grad`` works for every head.
    output : "model", "head" or callable, optional
        What the loss sees: ``"model"`` (default) the model's return value, ``"head"`` the
        head's output ``z``, or ``output(model_return) -> prediction`` (e.g. ``lambda r:
        r[0]`` for a model returning ``(actions, extras)``).
    chunk_rows : int, optional
        Rows per forward in :meth:`write` and :meth:`__call__` (default 4096).

    Examples
    --------
    >>> policy = nn.Sequential(nn.Linear(20, 256), nn.Tanh(), nn.Linear(256, 8))  # [mean|log_std]
    >>> embedder = Embedder(policy.eval(), head="2")            # gaussian_nll, "expected"
    >>> phi = embedder(obs)                                      # Tensor f32[n, 8 * 257]
    >>> embedder.write(obs, out=req.targets)                     # into a loaned view
    >>> embedder_demo = Embedder(policy, "2", label="demo")
    >>> embedder_demo.write(demo_obs, actions=demo_actions, out=req.conditioning)
    """

    def __init__(
        self,
        model: nn.Module,
        head: nn.Module | str,
        *,
        loss: str | Loss | Callable[..., torch.Tensor] = "gaussian_nll",
        label: str | None = None,
        embedding: str = "loss_gradient",
        method: str = "auto",
        output: str | Callable[[Any], Any] = "model",
        chunk_rows: int = 4096,
    ) -> None:
        self.model = model
        self.head, self.head_name = resolve_head(model, head)
        self.loss = resolve_loss(loss)
        is_callable = isinstance(self.loss, CallableLoss)
        if label is None:
            label = "demo" if is_callable else "expected"
        if label not in LABELS:
            raise ValueError(f"label must be one of {LABELS}; got {label!r}")
        if is_callable and label != "demo":
            raise ValueError(
                f"a callable loss is the loss at the targets it is given (label='demo'); "
                f"label={label!r} needs a named loss ('gaussian_nll', 'mse', 'l1')"
            )
        self.label = label
        if embedding not in EMBEDDINGS:
            raise ValueError(f"embedding must be one of {EMBEDDINGS}; got {embedding!r}")
        self.embedding = embedding
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}; got {method!r}")
        is_linear = isinstance(self.head, nn.Linear)
        if method == "closed_form" and not is_linear:
            raise ValueError(
                f"method='closed_form' needs an nn.Linear head; head {self.head_name!r} is a "
                f"{type(self.head).__name__} (use method='vmap_grad' or 'auto')"
            )
        self.method = ("closed_form" if is_linear else "vmap_grad") if method == "auto" else method
        if not (output in ("model", "head") or callable(output)):
            raise ValueError(f"output must be 'model', 'head' or a callable; got {output!r}")
        self.output = output
        if int(chunk_rows) < 1:
            raise ValueError(f"chunk_rows must be >= 1; got {chunk_rows}")
        self.chunk_rows = int(chunk_rows)

    # ------------------------------------------------------------------------------------------
    # Public API

    @property
    def device(self) -> torch.device:
        """The device of the head's parameters: every input tensor must be on it."""
        return next(self.head.parameters()).device

    @property
    def n_parameters(self) -> int:
        """Number of the head's parameters: the width of a loss-gradient embedding."""
        return sum(p.numel() for p in self.head.parameters())

    def dim(self, *inputs: Any, **kw_inputs: Any) -> int:
        """Embedding width d; for ``features`` / ``output_gradient`` one row of inputs is run.

        Parameters
        ----------
        *inputs, **kw_inputs
            As for :meth:`__call__` (only needed for ``features`` and ``output_gradient``;
            only the first row is used).
        """
        if self.embedding == "loss_gradient":
            return self.n_parameters
        inputs, kw_inputs = slice_rows((inputs, kw_inputs), 0, 1)
        return int(self(*inputs, **kw_inputs).shape[1])

    def __call__(
        self,
        *inputs: Any,
        actions: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        loss_inputs: dict[str, Any] | None = None,
        seed: int | None = None,
        row_offset: int = 0,
        **kw_inputs: Any,
    ) -> torch.Tensor:
        """Embed a batch of states.

        Parameters
        ----------
        *inputs, **kw_inputs
            Passed straight to ``model`` (one row per state on dim 0 of every tensor). The
            keywords below are the embedder's; a model keyword with one of these names needs a
            wrapper.
        actions : torch.Tensor, optional
            Demonstrated actions, the prediction's shape ``(n, ...)`` (``label="demo"`` with a
            named loss), or the targets handed to a callable loss.
        mask : torch.Tensor, optional
            1/True for elements that count, shape a leading part of the prediction's (e.g.
            ``(n, chunk)``) (named losses; see :func:`~amf_selector.torch.element_weights`).
        loss_inputs : dict, optional
            Extra per-row tensors for a callable loss, sliced with the rows.
        seed : int, optional
            Seed of the ``sampled`` label's noise (required for it).
        row_offset : int, optional
            Global index of row 0: row i's ``sampled`` noise is drawn for ``row_offset + i``,
            so splitting a batch into calls does not change the result.

        Returns
        -------
        torch.Tensor, shape (n, d), float32, on :attr:`device`

        Raises
        ------
        ValueError, TypeError
            For bad inputs (see the README's error list), and
            :class:`NonFiniteEmbeddingError` for NaN/inf rows.
        """
        batch = self._batch(inputs, kw_inputs, actions, mask, loss_inputs, seed, row_offset)
        if batch.n == 0:
            return torch.empty(0, self._dim_of_empty(), device=self.device)
        if batch.n <= self.chunk_rows:
            return self._checked_chunk(batch, 0, batch.n)  # one chunk: no gathering copy
        sink = TensorCopy(batch.n, self.device)
        write_chunks(partial(self._checked_chunk, batch), batch.n, self.chunk_rows, sink)
        assert sink.result is not None
        return sink.result

    def write(
        self,
        *inputs: Any,
        out: np.ndarray,
        actions: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        loss_inputs: dict[str, Any] | None = None,
        seed: int | None = None,
        row_offset: int = 0,
        copy: ChunkCopy | None = None,
        **kw_inputs: Any,
    ) -> np.ndarray:
        """Embed a batch chunk by chunk straight into ``out`` (bounded memory, rows in order).

        Every input and ``out`` are checked before anything is computed or written; each chunk
        is checked (finite) before it is copied. A chunk crosses to the host once: it is
        copied directly into its rows of ``out``.

        Parameters
        ----------
        *inputs, **kw_inputs, actions, mask, loss_inputs, seed, row_offset
            As for :meth:`__call__`.
        out : numpy.ndarray, shape (n, d), float32
            The destination, writable and C-contiguous: typically a loan's view
            (``req.targets``, ``req.candidates[i:j]``, ``req.conditioning``).
        copy : ChunkCopy, optional
            The copy step (default :class:`~amf_selector.torch.HostCopy` of ``out``); it is
            closed on every exit path.

        Returns
        -------
        numpy.ndarray
            ``out``.

        Notes
        -----
        If a chunk fails (a non-finite row), the chunks before it are already in ``out``;
        nothing is sent to the selector until the caller sends the loan, and a loan left by
        an exception is released unsent by its ``with`` block.
        """
        batch = self._batch(inputs, kw_inputs, actions, mask, loss_inputs, seed, row_offset)
        known = self.n_parameters if self.embedding == "loss_gradient" else None
        check_out(out, batch.n, known)
        if batch.n == 0:
            return out
        compute = partial(self._checked_chunk, batch)
        write_chunks(compute, batch.n, self.chunk_rows, copy or HostCopy(out))
        return out

    # ------------------------------------------------------------------------------------------
    # One batch

    def _batch(
        self,
        inputs: tuple[Any, ...],
        kw_inputs: dict[str, Any],
        actions: torch.Tensor | None,
        mask: torch.Tensor | None,
        loss_inputs: dict[str, Any] | None,
        seed: int | None,
        row_offset: int,
    ) -> _Rows:
        """Validate everything about one call before anything is computed."""
        is_callable = isinstance(self.loss, CallableLoss)
        if self.embedding != "features":
            if self.label == "sampled" and not isinstance(seed, int):
                raise ValueError(
                    "label='sampled' needs seed= : an int (the noise of row r is "
                    "drawn from (seed, row_offset + r))"
                )
            if self.label == "demo" and not is_callable and actions is None:
                raise ValueError(
                    "label='demo' needs actions= : the demonstrated actions, shaped like the "
                    "prediction (n, ...)"
                )
        if mask is not None and is_callable:
            raise ValueError("mask= is for named losses; pass it to a callable loss in loss_inputs")
        if loss_inputs is not None and not is_callable:
            raise ValueError("loss_inputs= is for a callable loss; named losses take actions/mask")
        if not isinstance(row_offset, int) or row_offset < 0:
            raise ValueError(f"row_offset must be an int >= 0; got {row_offset!r}")
        trees: dict[str, Any] = {"inputs": inputs, **kw_inputs}
        for name, value in (("actions", actions), ("mask", mask), ("loss_inputs", loss_inputs)):
            if value is not None:
                trees[name] = value
        for name in ("actions", "mask"):
            if name in trees and not isinstance(trees[name], torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor; got {type(trees[name]).__name__}")
        n = count_rows(trees)
        check_device(trees, self.device)
        if row_offset + n > 2**32:
            raise ValueError(f"row_offset + rows must be <= 2**32; got {row_offset} + {n}")
        return _Rows(inputs, kw_inputs, actions, mask, loss_inputs or {}, seed, row_offset, n)

    def _dim_of_empty(self) -> int:
        if self.embedding == "loss_gradient":
            return self.n_parameters
        raise ValueError(f"cannot tell the width of {self.embedding!r} embeddings of 0 rows")

    def _checked_chunk(self, batch: _Rows, start: int, stop: int) -> torch.Tensor:
        """Return the embeddings of rows ``[start, stop)`` of a batch, checked finite."""
        rows = self._embed(batch.chunk(start, stop))
        # One reduction pass: a row holding NaN or inf has a non-finite sum. Only then (or on
        # an overflowing sum of finite values) pay for the exact element-wise test.
        if not bool(torch.isfinite(rows.sum(dim=1)).all()):
            finite = torch.isfinite(rows).all(dim=1)
            if bool(finite.all()):
                return rows
            bad = torch.nonzero(~finite).flatten()
            shown = [start + int(i) for i in bad[:_ROWS_SHOWN]]
            raise NonFiniteEmbeddingError(shown, int(bad.numel()), (start, stop), batch.n)
        return rows

    def _embed(self, rows: _Rows) -> torch.Tensor:
        """Return the float32 embeddings of one chunk (not yet checked for finiteness)."""
        n = rows.n
        need_grad = self.embedding != "features"
        capture = HeadCapture(self.head, self.head_name, grad_after=need_grad)
        # Grad mode on for the loss (also when called under no_grad or inference_mode, whose
        # tensors autograd cannot record); the model's forward itself runs under no_grad.
        with torch.inference_mode(False), torch.enable_grad():
            with capture, torch.no_grad():
                returned = self.model(*rows.inputs, **rows.kw_inputs)
            x, z = capture.result(n)
            if not need_grad:
                return x.reshape(n, -1).to(torch.float32)
            g = self._output_gradient(returned, z, rows)
        if self.embedding == "output_gradient":
            return g.reshape(n, -1).to(torch.float32)
        if self.method == "closed_form":
            return _linear_closed_form(self.head, x, g)
        return _vmap_grad(self.head, x, g)

    def _output_gradient(self, returned: Any, z: torch.Tensor, rows: _Rows) -> torch.Tensor:
        """Return the gradient of every row's loss (or Fisher form) w.r.t. the head's output."""
        n = rows.n
        if self.output == "head":
            prediction = z
        elif self.output == "model":
            prediction = returned
        else:
            prediction = self.output(returned)  # type: ignore[operator]
        loss = self.loss
        if isinstance(loss, CallableLoss):
            surrogate = loss.per_sample(prediction, rows.actions, rows.loss_inputs, n).sum()
        else:
            terms = loss.terms(prediction)
            shape = terms[0].shape
            if len(shape) == 0 or shape[0] != n:
                raise ValueError(
                    f"the prediction has shape {tuple(shape)}; {loss.name} needs one row per "
                    f"state on dim 0 ({n} rows)"
                )
            noise = None
            if self.label == "sampled":
                assert rows.seed is not None
                index = torch.arange(rows.first_row, rows.first_row + n, device=z.device)
                noise = row_noise(
                    rows.seed, index, tuple(shape[1:]), kind=loss.noise, dtype=z.dtype
                )
            detached = [t.detach() for t in terms]
            coefs = loss.coefficients(detached, self.label, rows.actions, noise)
            weights = element_weights(shape, rows.mask, loss.reduction, z.dtype)
            surrogate = sum(((c * weights) * t).sum() for c, t in zip(coefs, terms, strict=True))
        if not isinstance(surrogate, torch.Tensor) or not surrogate.requires_grad:
            raise ValueError(
                f"the loss does not depend on the output of head {self.head_name!r}: pass the "
                "layer the prediction is computed from (or output='head')"
            )
        (g,) = torch.autograd.grad(surrogate, z, allow_unused=True)
        if g is None:
            raise ValueError(
                f"the loss does not depend on the output of head {self.head_name!r}: pass the "
                "layer the prediction is computed from (or output='head')"
            )
        return g


@dataclass(frozen=True)
class _Rows:
    """The validated arguments of one call, or of one chunk of it (rows sliced together)."""

    inputs: tuple[Any, ...]
    kw_inputs: dict[str, Any]
    actions: torch.Tensor | None
    mask: torch.Tensor | None
    loss_inputs: dict[str, Any]
    seed: int | None
    first_row: int  # global index of row 0: row_offset + where the chunk starts
    n: int

    def chunk(self, start: int, stop: int) -> _Rows:
        """Return rows ``[start, stop)`` of every per-row tensor (views, no copy)."""
        inputs, kw_inputs, actions, mask, loss_inputs = slice_rows(
            (self.inputs, self.kw_inputs, self.actions, self.mask, self.loss_inputs), start, stop
        )
        return _Rows(
            inputs,
            kw_inputs,
            actions,
            mask,
            loss_inputs,
            self.seed,
            self.first_row + start,
            stop - start,
        )


def _linear_closed_form(head: nn.Module, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Per-row gradient of an ``nn.Linear``: ``[vec(g^T x), sum(g)]`` over the extra axes."""
    assert isinstance(head, nn.Linear)
    n = x.shape[0]
    out_f, in_f = head.out_features, head.in_features
    x2 = x.reshape(n, -1, in_f)
    g2 = g.reshape(n, -1, out_f)
    d = out_f * in_f + (out_f if head.bias is not None else 0)
    emb = torch.empty(n, d, dtype=torch.float32, device=x.device)
    weight = emb[:, : out_f * in_f].view(n, out_f, in_f)
    if x2.shape[1] == 1:
        torch.mul(g2[:, 0, :, None], x2[:, 0, None, :], out=weight)  # outer product per row
    else:
        weight.copy_(torch.bmm(g2.transpose(1, 2), x2))  # sum over steps of g_t ⊗ x_t
    if head.bias is not None:
        emb[:, out_f * in_f :] = g2.sum(dim=1)
    return emb


def _vmap_grad(head: nn.Module, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Per-row gradient of ``<g_i, head(params, x_i)>`` w.r.t. the head's parameters."""
    params = {name: p.detach() for name, p in head.named_parameters()}

    def contribution(p: dict[str, torch.Tensor], x_row: torch.Tensor, g_row: torch.Tensor):
        z = functional_call(head, p, (x_row.unsqueeze(0),))
        return (z.squeeze(0) * g_row).sum()

    grads = vmap(grad(contribution), in_dims=(None, 0, 0))(params, x, g)
    n = x.shape[0]
    return torch.cat([grads[name].reshape(n, -1) for name in params], dim=1).to(torch.float32)
