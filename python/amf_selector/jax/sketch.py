"""Parameters beyond the last layer and the CountSketch, for the JAX embedder.

``Embedder(features, params=..., sketch=k, sketch_seed=s)`` differentiates the loss of every
row w.r.t. more than the head and, with ``sketch``, compresses each row to k columns:

* **params**: ``"last"`` (the head, the default), ``"all"`` (every leaf of the policy's
  ``params`` pytree), or a list of leaf paths or path prefixes, ``"/"``-joined dict keys and
  sequence indices (``"torso/1"``, ``"head/mean/kernel"``, ``"lora"`` for every leaf under a
  ``"lora"`` key). A JAX pytree has no ``requires_grad``: name the leaves a fine-tuning job
  trains. Columns: the chosen leaves in :func:`jax.tree_util.tree_flatten` order (dict keys
  sorted), each raveled row-major.
* **the sketch**: :mod:`amf_selector.countsketch`'s map, with the bucket and sign of every
  coordinate hashed inside the jitted function (uint32 arithmetic, fused by XLA into the
  scatter-add: no tables in memory), so the same seed and k give the same columns as the
  torch embedder and the numpy reference.
* **the memory bound**: rows are differentiated ``r`` at a time, ``r = min(chunk_rows,
  max_grad_bytes // (4 D))`` (a ``lax.map`` over micro-chunks), so at most ``4 r D <=
  max_grad_bytes`` bytes of per-sample gradients exist at once (XLA's temporary buffers are
  checked against it in ``tests/python/test_jax_sketch.py``); one row's gradient ``4 D`` must
  fit.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..countsketch import MAX_COORDINATES, sketch_key
from ..space import layout_fingerprint

__all__ = ["PARAMS", "countsketch", "leaf_paths", "select_leaves"]

#: Named choices of ``Embedder(params=...)`` (besides a list of leaf paths).
PARAMS: tuple[str, ...] = ("last", "all")

_MIX1 = 0x7FEB352D
_MIX2 = 0x846CA68B


def leaf_paths(tree: Any) -> list[tuple[str, tuple[int, ...]]]:
    """``(path, shape)`` of every leaf, in :func:`jax.tree_util.tree_flatten` order."""
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        out.append(("/".join(_key_name(k) for k in path), tuple(np.shape(leaf))))
    return out


def _key_name(key: Any) -> str:
    for attr in ("key", "idx", "name"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def select_leaves(tree: Any, params: str | Sequence[str]) -> tuple[int, ...]:
    """Return the indices (in flatten order) of the leaves ``params`` chooses (``"all"`` or paths).

    Raises
    ------
    TypeError
        If ``params`` is neither a name nor a sequence of strings.
    ValueError
        If a path matches no leaf (the message lists some), or the list is empty.
    """
    paths = [p for p, _ in leaf_paths(tree)]
    if isinstance(params, str):
        if params == "all":
            return tuple(range(len(paths)))
        raise ValueError(
            f"params must be 'last', 'all' or a list of leaf paths (e.g. ['torso/1', 'head']); "
            f"got {params!r}"
            + (
                " (a JAX pytree has no requires_grad: name the leaves you fine-tune)"
                if params == "trainable"
                else ""
            )
        )
    if not isinstance(params, Sequence) or not all(isinstance(n, str) for n in params):
        raise TypeError(f"params must be 'last', 'all' or a list of leaf paths; got {params!r}")
    if len(params) == 0:
        raise ValueError("params is an empty list: name at least one leaf path")
    chosen: set[int] = set()
    for name in params:
        hits = [i for i, p in enumerate(paths) if p == name or p.startswith(name.rstrip("/") + "/")]
        if not hits:
            raise ValueError(
                f"params names {name!r}, which is no leaf path or prefix of the policy's "
                f"params; leaves are e.g. {paths[:12]}"
            )
        chosen.update(hits)
    return tuple(sorted(chosen))


def layout_of(tree: Any, indices: Sequence[int]) -> tuple[int, str]:
    """``(D, fingerprint)`` of the chosen leaves."""
    entries = leaf_paths(tree)
    chosen = [entries[i] for i in indices]
    d = sum(int(np.prod(shape)) for _, shape in chosen)
    return d, layout_fingerprint(chosen)


def _mix(x: jax.Array) -> jax.Array:
    """lowbias32 of a uint32 array (JAX's uint32 products wrap modulo 2**32)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(_MIX1)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(_MIX2)
    return x ^ (x >> 16)


def countsketch(rows: jax.Array, k: int, seed: int, offset: int = 0) -> jax.Array:
    """CountSketch of rows of coordinates ``offset ..``: ``(n, D) -> (n, k)``, inside jit.

    Parameters
    ----------
    rows : jax.Array, shape (n, D)
        Exact rows (a micro-chunk of per-sample gradients).
    k, seed : int
        Sketch width and seed (static).
    offset : int, optional
        Coordinate of column 0.
    """
    d = rows.shape[1]
    if offset + d > MAX_COORDINATES:
        raise ValueError(f"sketched coordinates exceed the limit of 2**32; got {offset + d}")
    j = (jnp.arange(d, dtype=jnp.uint32) + jnp.uint32(offset)).astype(jnp.uint32)
    u = _mix(_mix(j) ^ jnp.uint32(sketch_key(seed)))
    buckets = ((u >> 1) % jnp.uint32(k)).astype(jnp.int32)
    signs = (1 - 2 * (u & 1).astype(jnp.int32)).astype(rows.dtype)
    out = jnp.zeros((rows.shape[0], k), rows.dtype)
    return out.at[:, buckets].add(rows * signs)


def micro_rows(n: int, row_bytes: int, max_grad_bytes: int) -> int:
    """r: rows differentiated at once, ``min(n, max_grad_bytes // row_bytes)``.

    Raises
    ------
    ValueError
        If one row's gradient (``row_bytes``) exceeds ``max_grad_bytes``.
    """
    if row_bytes > max_grad_bytes:
        raise ValueError(
            f"max_grad_bytes={max_grad_bytes:,} is less than one row's gradient ({row_bytes:,} "
            f"bytes); raise it to at least {row_bytes:,}"
        )
    return max(1, min(n, max_grad_bytes // max(row_bytes, 1)))


def bounded_rows(
    exact: Any,
    obs: Any,
    actions: Any,
    row_offset: jax.Array | int,
    *,
    rows_at_once: int,
    sketch: tuple[int, int] | None,
) -> jax.Array:
    """Rows of a chunk, ``rows_at_once`` at a time (``lax.map``), each micro-chunk sketched.

    Parameters
    ----------
    exact : callable
        ``exact(obs, actions, row_offset) -> f32[r, D]``: exact rows of a micro-chunk.
    obs, actions : array_like, shape (n, ...)
        The chunk (``actions`` may be None).
    row_offset : int
        Global index of the chunk's row 0 (a micro-chunk's is ``row_offset + start``).
    rows_at_once : int
        r (see :func:`micro_rows`).
    sketch : (k, seed) or None
        The sketch, or None for exact rows.
    """
    n = obs.shape[0]
    r = rows_at_once
    m = -(-n // r)
    pad = m * r - n

    def split(x: Any) -> Any:
        if x is None:
            return None
        x = jnp.asarray(x)
        if pad:
            x = jnp.concatenate([x, jnp.zeros((pad, *x.shape[1:]), x.dtype)], axis=0)
        return x.reshape(m, r, *x.shape[1:])

    offsets = jnp.arange(m, dtype=jnp.int32) * r + row_offset

    def one(args: Any) -> jax.Array:
        o, a, off = args
        rows = exact(o, a, off)
        return countsketch(rows, *sketch) if sketch is not None else rows

    out = jax.lax.map(one, (split(obs), split(actions), offsets))
    return out.reshape(m * r, out.shape[-1])[:n]
