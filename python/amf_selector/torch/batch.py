"""The model's inputs as a tree of tensors: count their rows, check their device, slice chunks.

The embedder passes the caller's positional and keyword inputs straight to the model, so it
treats them as a tree: ``dict``, ``list`` and ``tuple`` are containers (recursed into), a
``torch.Tensor`` is a per-row leaf (its dim 0 is the row), and anything else (numbers,
strings, ``None``, modules) is a constant passed unchanged to every chunk. A LeRobot batch
(a dict of ``observation.*`` tensors) is such a tree.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch

__all__ = ["check_device", "count_rows", "leaves", "map_tensors", "slice_rows"]


def leaves(tree: Any, path: str) -> Iterator[tuple[str, Any]]:
    """Yield ``(path, leaf)`` for every non-container leaf, depth first, in order."""
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from leaves(value, f"{path}[{key!r}]")
    elif isinstance(tree, list | tuple):
        for i, value in enumerate(tree):
            yield from leaves(value, f"{path}[{i}]")
    else:
        yield path, tree


def map_tensors(tree: Any, fn: Callable[[torch.Tensor], torch.Tensor]) -> Any:
    """Return ``tree`` with ``fn`` applied to every tensor leaf (containers rebuilt)."""
    if isinstance(tree, dict):
        return type(tree)((k, map_tensors(v, fn)) for k, v in tree.items())
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):  # a namedtuple
        return type(tree)(*(map_tensors(v, fn) for v in tree))
    if isinstance(tree, list | tuple):
        return type(tree)(map_tensors(v, fn) for v in tree)
    if isinstance(tree, torch.Tensor):
        return fn(tree)
    return tree


def count_rows(trees: dict[str, Any]) -> int:
    """Return the common number of rows (dim 0) of every tensor leaf of ``trees``.

    Parameters
    ----------
    trees : dict
        ``{name: tree}``, e.g. ``{"inputs": args, "actions": actions}``; names appear in
        errors.

    Raises
    ------
    TypeError
        If a leaf is a numpy array (the model takes tensors: convert with
        ``torch.from_numpy``) or a 0-d tensor.
    ValueError
        If there is no tensor at all, or two tensors disagree on their number of rows.
    """
    first: tuple[str, int] | None = None
    for name, tree in trees.items():
        for path, leaf in leaves(tree, name):
            if isinstance(leaf, np.ndarray):
                raise TypeError(
                    f"{path} is a numpy array; pass torch tensors (torch.from_numpy(x)) on the "
                    "embedder's device"
                )
            if not isinstance(leaf, torch.Tensor):
                continue
            if leaf.dim() == 0:
                raise TypeError(f"{path} is a 0-d tensor; every tensor input needs a row axis 0")
            rows = int(leaf.shape[0])
            if first is None:
                first = (path, rows)
            elif rows != first[1]:
                raise ValueError(
                    f"{path} has {rows} rows but {first[0]} has {first[1]}: every tensor "
                    "input is one row per state (dim 0); close over per-batch constants in "
                    "the model instead"
                )
    if first is None:
        raise ValueError("the inputs hold no tensor: nothing to embed")
    return first[1]


def check_device(trees: dict[str, Any], device: torch.device) -> None:
    """Raise ``ValueError`` naming the first tensor leaf that is not on ``device``."""
    for name, tree in trees.items():
        for path, leaf in leaves(tree, name):
            if isinstance(leaf, torch.Tensor) and leaf.device != device:
                raise ValueError(
                    f"{path} is on {leaf.device} but the embedder's head is on {device}: "
                    f"move it with .to({str(device)!r})"
                )


def slice_rows(tree: Any, start: int, stop: int) -> Any:
    """Return ``tree`` with every tensor leaf cut to rows ``[start, stop)`` (views, no copy)."""
    return map_tensors(tree, lambda t: t[start:stop])
