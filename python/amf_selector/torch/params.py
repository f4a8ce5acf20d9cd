"""Which parameters a loss-gradient embedding differentiates: ``Embedder(params=...)``.

* ``"last"`` (the default): the head's parameters, the AMF-NN kernel of the paper;
* ``"trainable"``: every parameter with ``requires_grad=True``, so the LoRA / PEFT adapters
  of a fine-tuning job whose base weights are frozen are picked up alone;
* ``"all"``: every parameter (an empirical neural tangent kernel of the loss);
* a list of names: parameter names (``"4.weight"``) or module names (``"model.decoder"``,
  meaning every parameter inside it), in any order.

The embedding's columns are the chosen parameters in ``model.named_parameters()`` order, each
flattened row-major (shared parameters once), whatever the order of the names given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from torch import nn

from ..space import layout_fingerprint

__all__ = ["PARAMS", "Selection", "select_parameters"]

#: Named choices of ``Embedder(params=...)`` (besides a list of names).
PARAMS: tuple[str, ...] = ("last", "trainable", "all")


@dataclass(frozen=True)
class Selection:
    """The differentiated parameters of an embedder.

    Attributes
    ----------
    kind : str
        ``"last"``, ``"trainable"``, ``"all"`` or ``"names"``.
    names : tuple of str
        Dotted names in ``model`` (``model.named_parameters()`` order).
    tensors : tuple of torch.nn.Parameter
        The parameters themselves.
    offsets : tuple of int
        Column of each parameter's first element in the embedding.
    """

    kind: str
    names: tuple[str, ...]
    tensors: tuple[nn.Parameter, ...]
    offsets: tuple[int, ...]

    @property
    def n_parameters(self) -> int:
        """D: the total number of chosen parameter elements."""
        return sum(p.numel() for p in self.tensors)

    @property
    def layout(self) -> str:
        """Fingerprint of the names and shapes (:func:`amf_selector.space.layout_fingerprint`)."""
        return layout_fingerprint(
            (n, tuple(p.shape)) for n, p in zip(self.names, self.tensors, strict=True)
        )


def select_parameters(model: nn.Module, head: nn.Module, params: str | Sequence[str]) -> Selection:
    """Resolve ``params`` to the parameters of ``model`` it names.

    Parameters
    ----------
    model : torch.nn.Module
        The policy.
    head : torch.nn.Module
        Its last layer (a submodule of ``model``), for ``"last"``.
    params : {"last", "trainable", "all"} or sequence of str
        See the module docstring.

    Raises
    ------
    TypeError
        If ``params`` is neither a known name nor a sequence of strings.
    ValueError
        If a name is in neither ``model.named_parameters()`` nor ``model.named_modules()``,
        if nothing is selected (e.g. ``"trainable"`` with every parameter frozen), or if a
        chosen parameter is lazy (uninitialised) or on another device than the others.
    """
    named = list(model.named_parameters())
    if isinstance(params, str):
        if params not in PARAMS:
            raise ValueError(
                f"params must be one of {PARAMS} or a list of parameter / module names; got "
                f"{params!r}"
            )
        kind = params
        if kind == "last":
            head_ids = {id(p) for p in head.parameters()}
            chosen = [(n, p) for n, p in named if id(p) in head_ids]
        elif kind == "trainable":
            chosen = [(n, p) for n, p in named if p.requires_grad]
            if not chosen:
                raise ValueError(
                    "params='trainable' selected nothing: every parameter of the model has "
                    "requires_grad=False (unfreeze the layers you fine-tune, or name them)"
                )
        else:
            chosen = named
    else:
        kind = "names"
        chosen = _by_names(model, named, params)
    if not chosen:
        raise ValueError(f"params={params!r} selected no parameter of the model")
    for name, p in chosen:
        if isinstance(p, nn.parameter.UninitializedParameter):
            raise ValueError(
                f"parameter {name!r} is lazy and not initialised yet; run one forward pass "
                "of the model first"
            )
    devices = {p.device for _, p in chosen}
    if len(devices) > 1:
        raise ValueError(
            f"the chosen parameters are on several devices: {sorted(map(str, devices))}"
        )
    offsets, total = [], 0
    for _, p in chosen:
        offsets.append(total)
        total += p.numel()
    return Selection(
        kind,
        tuple(n for n, _ in chosen),
        tuple(p for _, p in chosen),
        tuple(offsets),
    )


def _by_names(
    model: nn.Module, named: list[tuple[str, nn.Parameter]], names: Sequence[str]
) -> list[tuple[str, nn.Parameter]]:
    if not isinstance(names, Sequence) or not all(isinstance(n, str) for n in names):
        raise TypeError(
            f"params must be one of {PARAMS} or a list of parameter / module names; got "
            f"{type(names).__name__}"
        )
    if len(names) == 0:
        raise ValueError("params is an empty list: name at least one parameter or module")
    by_name = dict(named)
    modules = dict(model.named_modules())
    wanted: set[int] = set()
    for name in names:
        if name in by_name:
            wanted.add(id(by_name[name]))
        elif name in modules:
            inside = [id(p) for p in modules[name].parameters()]
            if not inside:
                raise ValueError(f"module {name!r} of params has no parameters")
            wanted.update(inside)
        else:
            known = [n for n, _ in named][:12]
            raise ValueError(
                f"params names {name!r}, which is neither a parameter nor a module of the "
                f"model; parameters are e.g. {known}"
            )
    return [(n, p) for n, p in named if id(p) in wanted]
