"""The chunk loop of ``Embedder.write``: compute rows ``[a, b)``, hand them to a copy step.

Two small pieces, kept apart so that each can be replaced on its own:

* :func:`write_chunks` walks the rows in order in chunks of a fixed size, asks ``compute(a,
  b)`` for each chunk and passes the result to the copy step; the copy step is closed on every
  exit path (success, error, ``KeyboardInterrupt``), so one that holds resources (a segment
  registered with CUDA, pinned staging buffers, pending asynchronous copies) always releases
  them.
* a :class:`ChunkCopy` moves one computed chunk into rows ``[a, b)`` of the destination.
  :class:`HostCopy`, the default, does it with one ``Tensor.copy_`` straight into a numpy array
  (e.g. a loaned shared-memory view): a plain copy for CPU tensors, a synchronous
  device-to-pageable-host copy for GPU tensors. :class:`amf_selector.gpu.PinnedCopy` is the
  one for GPU tensors: it registers the loan's shared-memory segment with CUDA and copies
  asynchronously, double-buffered (:func:`default_copy` picks it for a CUDA embedder).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch

from ..gpu import PinnedCopy, copy_plain

__all__ = ["ChunkCopy", "HostCopy", "TensorCopy", "check_out", "default_copy", "write_chunks"]


class ChunkCopy(Protocol):
    """Receives the computed chunks of one write, in row order.

    ``prepare(dim)`` is called once, before the first chunk is copied, with the embedding's
    width; ``__call__(start, stop, rows)`` copies ``rows`` (a tensor of shape ``(stop - start,
    dim)``) into rows ``[start, stop)`` of the destination; ``close()`` is called exactly once
    at the end, whether the write succeeded or not, and must wait for (or cancel) anything still
    in flight.
    """

    def prepare(self, dim: int) -> None:
        """Check that the destination has ``dim`` columns (raise before anything is copied)."""

    def __call__(self, start: int, stop: int, rows: torch.Tensor) -> None:
        """Copy one chunk into rows ``[start, stop)``."""

    def close(self) -> None:
        """Finish: wait for pending copies and release resources."""


def check_out(out: object, n_rows: int, dim: int | None = None) -> np.ndarray:
    """Check that ``out`` can take ``n_rows`` rows of float32 embeddings in place.

    Parameters
    ----------
    out : object
        The destination: a numpy array or a loan's view (``req.targets``,
        ``req.candidates[i:j]``).
    n_rows : int
        Rows to be written.
    dim : int, optional
        The embedding's width, when it is known before computing.

    Returns
    -------
    numpy.ndarray
        ``out``.

    Raises
    ------
    TypeError
        If ``out`` is not a numpy array or not float32.
    ValueError
        If it has the wrong shape, is read-only (e.g. a released loan) or not C-contiguous.
    """
    if not isinstance(out, np.ndarray):
        raise TypeError(
            f"out must be a numpy array (e.g. a loan's view req.targets); got {type(out).__name__}"
        )
    if out.dtype != np.float32:
        raise TypeError(f"out must be float32 (the wire's row type); got {out.dtype}")
    want = f"({n_rows}, {dim if dim is not None else 'd'})"
    if out.ndim != 2 or out.shape[0] != n_rows or (dim is not None and out.shape[1] != dim):
        raise ValueError(f"out must have shape {want} for {n_rows} rows; got {out.shape}")
    if not out.flags.writeable:
        raise ValueError("out is read-only (a released loan?); pass a writable array or view")
    if not out.flags.c_contiguous:
        raise ValueError(
            "out must be C-contiguous (rows one after another, as a loan's views and their row "
            f"slices are); got strides {out.strides}"
        )
    return out


class HostCopy:
    """Copy each chunk straight into its rows of a numpy array: one copy per chunk.

    Parameters
    ----------
    out : numpy.ndarray, shape (n, d), float32
        The destination (checked by :func:`check_out`).
    """

    def __init__(self, out: np.ndarray) -> None:
        self.out = out

    def prepare(self, dim: int) -> None:
        """Check the destination's width."""
        if self.out.shape[1] != dim:
            raise ValueError(
                f"out has {self.out.shape[1]} columns but the embedding has {dim}: "
                f"out must have shape ({self.out.shape[0]}, {dim})"
            )

    def __call__(self, start: int, stop: int, rows: torch.Tensor) -> None:
        """Copy ``rows`` into ``out[start:stop]`` (blocking).

        Device rows are cut at the registered cells of ``out``'s segment, if any
        (:func:`amf_selector.gpu.copy_plain`): CUDA refuses one copy across a registration's end.
        """
        copy_plain(self.out[start:stop], rows, stop - start)

    def close(self) -> None:
        """Nothing is left in flight: each copy above is synchronous."""


def default_copy(out: np.ndarray, device: torch.device) -> ChunkCopy:
    """Return the copy step of a write into ``out`` from an embedder on ``device``.

    :class:`HostCopy` on the CPU; on a CUDA device :class:`amf_selector.gpu.PinnedCopy`
    (registered loan, asynchronous, double-buffered), which falls back to the plain copy by
    itself, logging why once, where registration is not possible (e.g. ``out`` is an ordinary
    numpy array rather than a loan's view).
    """
    if device.type == "cuda":
        return PinnedCopy(out)
    return HostCopy(out)


class TensorCopy:
    """Gather the chunks into one tensor on the embedder's device (``Embedder.__call__``)."""

    def __init__(self, n_rows: int, device: torch.device) -> None:
        self.n_rows = n_rows
        self.device = device
        self.result: torch.Tensor | None = None

    def prepare(self, dim: int) -> None:
        """Allocate the result, now that its width is known."""
        self.result = torch.empty(self.n_rows, dim, dtype=torch.float32, device=self.device)

    def __call__(self, start: int, stop: int, rows: torch.Tensor) -> None:
        """Place one chunk."""
        assert self.result is not None
        self.result[start:stop] = rows

    def close(self) -> None:
        """Nothing to release."""


def write_chunks(
    compute: Callable[[int, int], torch.Tensor],
    n_rows: int,
    chunk_rows: int,
    copy: ChunkCopy,
) -> None:
    """Compute rows ``[0, n_rows)`` chunk by chunk, in order, and copy each chunk.

    Parameters
    ----------
    compute : callable
        ``compute(start, stop) -> Tensor[stop - start, d]``: the embeddings of rows
        ``[start, stop)``, validated (it raises before returning a bad chunk).
    n_rows : int
        Number of rows.
    chunk_rows : int
        Rows per chunk (the last chunk may be shorter).
    copy : ChunkCopy
        Where the chunks go; prepared before the first copy, closed on every exit path.
    """
    try:
        for start in range(0, n_rows, chunk_rows):
            stop = min(start + chunk_rows, n_rows)
            rows = compute(start, stop)
            if start == 0:
                copy.prepare(int(rows.shape[1]))
            copy(start, stop, rows)
    finally:
        copy.close()
