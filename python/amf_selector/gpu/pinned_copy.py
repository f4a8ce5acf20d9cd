"""Chunks computed on a CUDA device into a registered loan: asynchronous and double-buffered.

:class:`PinnedCopy` is a chunk copy step (``prepare(dim)``, ``__call__(start, stop, rows)``,
``close()``, the protocol of :class:`amf_selector.torch.ChunkCopy`) for producers that compute
embeddings chunk by chunk on a GPU (``amf_selector.torch.Embedder.write``,
``amf_selector.jax.write_embeddings``):

1. At the first chunk it registers the cells of the shared-memory segment that ``out`` lies in
   (:func:`~amf_selector.gpu.pinned_segments`: once per segment, not per request).
2. Each chunk is copied with ``cudaMemcpyAsync`` on a side stream that first waits for the
   producer's stream; the call returns at once, so the producer computes the next chunk while
   the copy engine moves this one over PCIe.
3. Double buffering: before it enqueues chunk ``i`` it waits (on the host) for chunk ``i - 1``'s
   copy, so at most one copy is in flight while the next chunk is computed, and the device holds
   at most two chunks however fast it computes. The chunk's tensor is kept alive until its copy
   is done (the allocator cannot hand its memory to the next chunk early).
4. ``close()`` waits for the side stream, on every exit path, so nothing is written into
   ``out`` after the write returns or raises.

It falls back to the plain (blocking, pageable) copy where registration is not possible: rows
on the CPU (nothing to do: silently), no CUDA binding (neither CuPy nor torch, or no device), a
driver that refuses, ``out`` not in a shared-memory segment, the pinning budget spent. Each of
those reasons is logged once per process (logger ``amf_selector.gpu``, WARNING) and kept in
:attr:`PinnedCopy.fallback_reason`.
"""

from __future__ import annotations

import bisect
import logging
from typing import Any

import numpy as np

from .bindings import Binding, binding_for, is_cuda_array, is_torch_tensor
from .segments import NotPinnable, PinnedSegments, log_fallback, pinned_segments

__all__ = ["PinnedCopy", "copy_plain"]

_log = logging.getLogger("amf_selector.gpu")


class PinnedCopy:
    """Copy chunks into ``out`` asynchronously through a CUDA-registered loan (else plainly).

    Parameters
    ----------
    out : numpy.ndarray, shape (n, d), float32
        The destination, C-contiguous and writable: a loan's view (``req.targets``,
        ``req.candidates[i:j]``).
    segments : PinnedSegments, optional
        The registry (default the process's :func:`~amf_selector.gpu.pinned_segments`).
    binding : {"torch", "cupy"} or Binding, optional
        The runtime calls (default :func:`~amf_selector.gpu.bindings.binding_for` the first
        chunk: torch for torch tensors, CuPy then torch for other arrays). A :class:`Binding`
        object is used for whatever rows it is given (tests inject one that needs no GPU).

    Attributes
    ----------
    mode : {"pinned", "plain"} or None
        How the chunks are copied, decided at the first chunk.
    fallback_reason : str or None
        Why the copy is plain.
    """

    def __init__(
        self,
        out: np.ndarray,
        *,
        segments: PinnedSegments | None = None,
        binding: str | Binding | None = None,
    ) -> None:
        if not isinstance(out, np.ndarray) or out.ndim != 2:
            raise TypeError("out must be a 2-D numpy array (a loan's view)")
        if out.dtype != np.float32 or not out.flags.c_contiguous or not out.flags.writeable:
            raise ValueError("out must be float32, C-contiguous and writable")
        self.out = out
        self._flat = out.reshape(-1)  # a view: out is C-contiguous
        self._segments = segments
        self._binding_choice = binding
        self._binding: Binding | None = None
        self._stream: Any = None
        self._splits: list[int] = []  # element offsets into _flat where a copy must be split
        self._in_flight: tuple[Any, Any, Any] | None = None  # (event, flat source, rows)
        self.mode: str | None = None
        self.fallback_reason: str | None = None

    def prepare(self, dim: int) -> None:
        """Check the destination's width."""
        if self.out.shape[1] != dim:
            raise ValueError(
                f"out has {self.out.shape[1]} columns but the embedding has {dim}: "
                f"out must have shape ({self.out.shape[0]}, {dim})"
            )

    def __call__(self, start: int, stop: int, rows: Any) -> None:
        """Copy the first ``stop - start`` rows of ``rows`` into ``out[start:stop]``.

        ``rows`` may have more rows than that (a padded last chunk); it must have ``d`` columns.
        """
        if not (0 <= start <= stop <= self.out.shape[0]):
            raise ValueError(f"rows [{start}, {stop}) are outside out ({self.out.shape[0]} rows)")
        if rows.shape[0] < stop - start or tuple(rows.shape[1:]) != self.out.shape[1:]:
            raise ValueError(
                f"a chunk of shape {tuple(rows.shape)} cannot fill rows [{start}, {stop}) of "
                f"out of shape {self.out.shape}"
            )
        if self.mode is None:
            self._choose(rows)
        if self.mode == "plain":
            copy_plain(self.out[start:stop], rows, stop - start, self._segments)
        else:
            self._enqueue(start, stop, rows)

    def close(self) -> None:
        """Wait for every copy in flight (on every exit path of a write); drop the chunk."""
        try:
            if self._stream is not None:
                assert self._binding is not None
                self._binding.synchronize(self._stream)
        finally:
            self._in_flight = None  # only now may the allocator reuse the chunk's memory

    # ------------------------------------------------------------------------------------------

    def _choose(self, rows: Any) -> None:
        """Decide at the first chunk: register the segment and copy asynchronously, or plainly."""
        binding = self._binding_choice
        if binding is None or isinstance(binding, str):
            if not is_cuda_array(rows):
                self._plain("the rows are not on a CUDA device", log=False)
                return
        try:
            if binding is None or isinstance(binding, str):
                binding = binding_for(rows, binding)
        except RuntimeError as err:  # no binding could be made
            self._plain(str(err))
            return
        try:
            binding.flat(rows)
        except (BufferError, TypeError, ValueError, RuntimeError) as err:
            self._plain(f"{binding.name} cannot take the rows ({type(err).__name__}: {err})")
            return
        try:
            segments = self._segments if self._segments is not None else pinned_segments()
            splits = segments.pin(self.out, binding.registrar)
        except NotPinnable as err:
            self._plain(err.reason)
            return
        itemsize = self.out.itemsize
        self._splits = [b // itemsize for b in splits]
        self._binding = binding
        self.mode = "pinned"

    def _plain(self, reason: str, *, log: bool = True) -> None:
        self.mode = "plain"
        self.fallback_reason = reason
        if log:
            log_fallback(reason)
        else:
            _log.debug("plain copy: %s", reason)

    def _enqueue(self, start: int, stop: int, rows: Any) -> None:
        binding = self._binding
        assert binding is not None
        flat = binding.flat(rows)
        if self._stream is None:
            self._stream = binding.side_stream(flat)
        if self._in_flight is not None:  # double buffering: the previous chunk's copy is done
            binding.wait(self._in_flight[0])
            self._in_flight = None
        width = self.out.shape[1]
        lo, hi = start * width, stop * width
        binding.after_producer(self._stream, flat)
        for a, b in self._pieces(lo, hi):
            binding.copy_to_host(self._flat[a:b], flat[a - lo : b - lo], self._stream)
        self._in_flight = (binding.record(self._stream), flat, rows)

    def _pieces(self, lo: int, hi: int) -> list[tuple[int, int]]:
        """Split ``[lo, hi)`` (elements of the flat out) at registration boundaries."""
        return _pieces(self._splits, lo, hi)


def _pieces(splits: list[int], lo: int, hi: int) -> list[tuple[int, int]]:
    """Cut ``[lo, hi)`` at the sorted ``splits`` that fall strictly inside it."""
    first = bisect.bisect_right(splits, lo)
    last = bisect.bisect_left(splits, hi)
    edges = [lo, *splits[first:last], hi]
    return [(a, b) for a, b in zip(edges, edges[1:], strict=False) if b > a]


def copy_plain(dst: np.ndarray, rows: Any, n: int, segments: PinnedSegments | None = None) -> None:
    """Copy the first ``n`` rows of ``rows`` into ``dst``, blocking (pageable for device rows).

    A torch CUDA tensor is copied straight into ``dst``'s memory, cut at the registered cells of
    its segment (:meth:`PinnedSegments.splits`): CUDA refuses a copy that runs from a registered
    range into memory outside it, which a plain copy into a partly registered loan would do.
    Other arrays go through host memory first (``numpy.asarray``), which needs no cut.

    Parameters
    ----------
    dst : numpy.ndarray
        C-contiguous destination of ``n`` rows.
    rows : torch.Tensor or array
        At least ``n`` rows of ``dst``'s width.
    n : int
        Rows to copy.
    segments : PinnedSegments, optional
        The registry whose cells to respect (default the process's).
    """
    if not is_torch_tensor(rows):
        np.copyto(dst, np.asarray(rows)[:n], casting="same_kind")
        return
    import torch

    src = rows[:n]
    if not src.is_cuda:
        torch.from_numpy(dst).copy_(src)
        return
    registry = segments if segments is not None else pinned_segments()
    cuts = [b // dst.itemsize for b in registry.splits(dst)]
    flat_dst, flat_src = torch.from_numpy(dst.reshape(-1)), src.reshape(-1)
    for a, b in _pieces(cuts, 0, flat_dst.numel()):  # one piece when nothing is registered
        flat_dst[a:b].copy_(flat_src[a:b])
