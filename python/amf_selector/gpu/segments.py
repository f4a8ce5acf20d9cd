"""Shared-memory segments registered (page-locked) with CUDA: once per segment, undone in time.

A device-to-host copy reaches the PCIe link's speed only into page-locked memory; into ordinary
(pageable) memory the driver stages it through a bounce buffer of its own at a fraction of that.
A loan's views live in an iceoryx2 data segment, a shared file mapping in ``/dev/shm``.
:class:`PinnedSegments` registers that mapping with CUDA (``cudaHostRegister``) the first time a
write targets it and keeps the registration for the next requests, which land in the same
segment: registering costs far more than one copy (it faults in and locks every page).

What is registered
    Not the whole segment: iceoryx2 sizes it for the largest loans it may hand out (640 MiB for
    the client's default 64 MiB requests; gigabytes of a sparse file for larger ones), and
    registering pins, so every page of it would be allocated and locked. The mapping is cut into
    cells of ``cell_bytes`` (16 MiB) aligned to its start; a write registers the cells its
    destination touches, so at most one cell's worth beyond each end of a loan is pinned that no
    loan has used yet. Cells never overlap, so no registration is ever made twice; a copy is
    split at cell boundaries so that each piece lies in one registration. All of a process's
    cells together stay under ``max_pinned_bytes`` (default a quarter of physical memory); a
    write past it is refused (and copied the plain way).

When a registration ends
    Registrations belong to the segment, not to one request, and end when it goes away:

    * a client closes or reconnects (its ports, and with them its segment, are deleted):
      :class:`~amf_selector.Client` runs the unmap hook that this registry adds
      (:func:`amf_selector.client.add_unmap_hook`) first, which unregisters everything;
    * the process exits normally: an ``atexit`` handler unregisters everything (the driver drops
      whatever a killed process leaves);
    * the mapping was replaced behind the registry's back (iceoryx2 moves to a larger segment
      when a loan outgrows it): before each write every cached mapping is checked
      (:func:`~amf_selector.gpu.maps.still_mapped`) and a vanished one is unregistered then, so a
      copy never lands in a registration of pages that are no longer the loan's;
    * :meth:`PinnedSegments.release` is called.

    A write itself never leaves a copy in flight (every exit path of
    :class:`~amf_selector.gpu.PinnedCopy` waits for its copies), so a loan can be released or
    sent as soon as the write returns or raises.

The registry takes a :class:`Registrar` (two calls: register and unregister a range), so its
bookkeeping is tested without a GPU by one that counts; the real ones live in
:mod:`~amf_selector.gpu.bindings`.
"""

from __future__ import annotations

import atexit
import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Protocol

import numpy as np

from ..client import add_unmap_hook, remove_unmap_hook
from .maps import Mapping, find_mapping, overlapping, read_maps, still_mapped

__all__ = [
    "CELL_BYTES",
    "NotPinnable",
    "PinnedSegments",
    "Registrar",
    "RegistrationRefused",
    "log_fallback",
    "pinned_segments",
]

#: Granularity of registration: cells of this size, aligned to the start of the mapping.
CELL_BYTES = 16 << 20

_log = logging.getLogger("amf_selector.gpu")
_logged_reasons: set[str] = set()


def log_fallback(reason: str) -> None:
    """Log once per process and reason that a write fell back to the plain (pageable) copy."""
    if reason not in _logged_reasons:
        _logged_reasons.add(reason)
        _log.warning("plain device-to-host copy (pageable memory, not at link speed): %s", reason)


class RegistrationRefused(RuntimeError):
    """CUDA refused to register or unregister a range; the message is the driver's."""


class NotPinnable(Exception):
    """``out`` cannot be registered; :attr:`reason` says why (the copy falls back to plain)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Registrar(Protocol):
    """Registers host memory with CUDA (``cudaHostRegister`` / ``cudaHostUnregister``)."""

    name: str

    def register(self, ptr: int, nbytes: int) -> None:
        """Page-lock ``[ptr, ptr + nbytes)`` for every device; raise RegistrationRefused."""

    def unregister(self, ptr: int) -> None:
        """Undo ``register(ptr, ...)``; raise RegistrationRefused."""


@dataclass(frozen=True)
class _Cell:
    start: int
    end: int
    registrar: Registrar


def _default_max_pinned() -> int:
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 4
    except (OSError, ValueError):
        return 4 << 30


class PinnedSegments:
    """The CUDA registrations of shared-memory mappings of this process, by cell.

    Parameters
    ----------
    cell_bytes : int, optional
        Registration granularity (default :data:`CELL_BYTES`, 16 MiB; a multiple of the page
        size).
    max_pinned_bytes : int, optional
        Most bytes registered at once (default a quarter of physical memory).
    unmap_hook : bool, optional
        Release everything before any :class:`~amf_selector.Client` deletes its ports (default
        True; :meth:`close` removes the hook).
    maps : callable, optional
        Returns this process's mappings (default :func:`~amf_selector.gpu.maps.read_maps`).
    mapped : callable, optional
        ``mapped(mapping) -> bool | None``, whether a mapping is still there (default
        :func:`~amf_selector.gpu.maps.still_mapped`).

    Attributes
    ----------
    registered, unregistered : int
        Registrations made and undone so far (cells).
    """

    def __init__(
        self,
        *,
        cell_bytes: int = CELL_BYTES,
        max_pinned_bytes: int | None = None,
        unmap_hook: bool = True,
        maps: Callable[[], list[Mapping]] = read_maps,
        mapped: Callable[[Mapping], bool | None] = still_mapped,
    ) -> None:
        page = os.sysconf("SC_PAGE_SIZE")
        if cell_bytes < page or cell_bytes % page:
            raise ValueError(f"cell_bytes must be a positive multiple of {page}; got {cell_bytes}")
        self.cell_bytes = int(cell_bytes)
        self.max_pinned_bytes = (
            _default_max_pinned() if max_pinned_bytes is None else int(max_pinned_bytes)
        )
        self._maps = maps
        self._mapped = mapped
        self._lock = threading.RLock()
        self._cells: dict[Mapping, dict[int, _Cell]] = {}
        self.registered = 0
        self.unregistered = 0
        self._hooked = unmap_hook
        if unmap_hook:
            add_unmap_hook(self.release)

    @property
    def pinned_bytes(self) -> int:
        """Bytes registered now."""
        with self._lock:
            return sum(c.end - c.start for cells in self._cells.values() for c in cells.values())

    @property
    def mappings(self) -> list[Mapping]:
        """The mappings that have registered cells."""
        with self._lock:
            return list(self._cells)

    def pin(self, view: np.ndarray, registrar: Registrar) -> tuple[int, ...]:
        """Make every byte of ``view`` lie in a registered cell.

        Parameters
        ----------
        view : numpy.ndarray
            A C-contiguous array (a loan's view), not empty.
        registrar : Registrar
            Registers the cells still missing.

        Returns
        -------
        tuple of int
            The cell boundaries strictly inside the view, as byte offsets from its start: a copy
            into the view must be split there (each piece then lies in one registration).

        Raises
        ------
        NotPinnable
            With the reason: the view is not in one shared, writable file mapping (a plain
            numpy array, a private or read-only mapping), registering it would pass
            ``max_pinned_bytes``, or CUDA refused.
        """
        addr, nbytes = int(view.ctypes.data), int(view.nbytes)
        if nbytes == 0 or not view.flags.c_contiguous:
            raise NotPinnable("out is empty or not C-contiguous")
        with self._lock:
            self._drop_stale()
            mapping = self._mapping_of(addr, nbytes)
            first = (addr - mapping.start) // self.cell_bytes
            last = (addr + nbytes - 1 - mapping.start) // self.cell_bytes
            cells = self._cells.setdefault(mapping, {})
            missing = [k for k in range(first, last + 1) if k not in cells]
            extra = sum(
                end - start for start, end in map(partial(self._cell_range, mapping), missing)
            )
            if self.pinned_bytes + extra > self.max_pinned_bytes:
                if not cells:
                    del self._cells[mapping]
                raise NotPinnable(
                    f"registering {extra >> 20} MiB more of {mapping.path} would pin more than "
                    f"max_pinned_bytes={self.max_pinned_bytes >> 20} MiB "
                    f"({self.pinned_bytes >> 20} MiB pinned now)"
                )
            for k in missing:
                self._register(mapping, k, registrar)
            return self._inner_bounds(mapping, addr, nbytes)

    def splits(self, view: np.ndarray) -> tuple[int, ...]:
        """Where a plain copy into ``view`` must be split, without registering anything.

        CUDA refuses a device-to-host copy whose destination runs from a registered range into
        memory outside it ("invalid argument"), so once a segment has registered cells, every
        copy into it, pinned or plain, must be cut at the cell boundaries. A view in a mapping
        without registered cells needs no split.

        Returns
        -------
        tuple of int
            As for :meth:`pin`: the cell boundaries strictly inside the view, as byte offsets
            from its start; empty if no cell of its mapping is registered.
        """
        addr, nbytes = int(view.ctypes.data), int(view.nbytes)
        with self._lock:
            for mapping in self._cells:
                if nbytes and mapping.contains(addr, nbytes):
                    return self._inner_bounds(mapping, addr, nbytes)
        return ()

    def release(self) -> None:
        """Unregister every cell (failures are logged, never raised); later writes register again.

        Call it only while no copy into a registered segment is in flight (writes wait for
        their copies before they return, so between writes is always safe).
        """
        with self._lock:
            for mapping in list(self._cells):
                self._forget(mapping)

    def close(self) -> None:
        """Release everything and remove the client unmap hook."""
        self.release()
        if self._hooked:
            remove_unmap_hook(self.release)
            self._hooked = False

    # ------------------------------------------------------------------------------------------

    def _inner_bounds(self, mapping: Mapping, addr: int, nbytes: int) -> tuple[int, ...]:
        """Cell boundaries strictly inside ``[addr, addr + nbytes)``, relative to ``addr``."""
        first = (addr - mapping.start) // self.cell_bytes
        last = (addr + nbytes - 1 - mapping.start) // self.cell_bytes
        return tuple(mapping.start + k * self.cell_bytes - addr for k in range(first + 1, last + 1))

    def _cell_range(self, mapping: Mapping, k: int) -> tuple[int, int]:
        start = mapping.start + k * self.cell_bytes
        return start, min(start + self.cell_bytes, mapping.end)

    def _mapping_of(self, addr: int, nbytes: int) -> Mapping:
        for mapping in self._cells:  # checked by _drop_stale just before
            if mapping.contains(addr, nbytes):
                return mapping
        maps = self._maps()
        mapping = find_mapping(addr, nbytes, maps)
        # Private memory is named as such even where it spans several mappings.
        spanned = [mapping] if mapping else overlapping(addr, nbytes, maps)
        private = [m for m in spanned if not (m.shared and m.file_backed)]
        if private:
            where = private[0].path or "anonymous memory"
            spans = "" if len(spanned) == 1 else f"; it spans {len(spanned)} mappings"
            raise NotPinnable(
                f"out is in private process memory ({where}, {private[0].perms}{spans}), not in "
                "a shared-memory segment: registering memory whose lifetime the registry cannot "
                "see is unsafe; write into a loan's view (client.loan(...)) or copy into torch "
                "pinned memory yourself"
            )
        if mapping is None:
            raise NotPinnable(
                "out does not lie in one memory mapping of this process (or /proc/self/maps is "
                "unreadable)"
            )
        if not mapping.writable:
            raise NotPinnable(f"out is in a read-only mapping of {mapping.path}")
        return mapping

    def _register(self, mapping: Mapping, k: int, registrar: Registrar) -> None:
        start, end = self._cell_range(mapping, k)
        try:
            registrar.register(start, end - start)
        except RegistrationRefused as err:
            raise NotPinnable(
                f"CUDA refused to register {(end - start) >> 20} MiB of {mapping.path} "
                f"({registrar.name}): {err}"
            ) from err
        except BaseException:
            # Interrupted (KeyboardInterrupt) or failed oddly: the range may or may not be
            # registered now. Undo it if it is, so nothing stays pinned that nobody tracks.
            try:
                registrar.unregister(start)
            except BaseException:
                pass  # it was not registered after all: nothing to undo
            raise
        self._cells[mapping][k] = _Cell(start, end, registrar)
        self.registered += 1

    def _forget(self, mapping: Mapping) -> None:
        """Unregister the cells of one mapping and drop them (failures logged)."""
        cells = self._cells.pop(mapping, {})
        for cell in cells.values():
            try:
                cell.registrar.unregister(cell.start)
            except Exception as err:  # a driver that refuses: log, keep serving
                _log.warning(
                    "cudaHostUnregister of %d MiB of %s failed: %s",
                    (cell.end - cell.start) >> 20,
                    mapping.path,
                    err,
                )
            self.unregistered += 1

    def _drop_stale(self) -> None:
        """Forget the mappings that were unmapped or replaced since they were registered."""
        current: list[Mapping] | None = None
        for mapping in list(self._cells):
            alive = self._mapped(mapping)
            if alive is None:  # cannot tell cheaply: compare with the maps file
                if current is None:
                    current = self._maps()
                alive = mapping in current
            if not alive:
                self._forget(mapping)


_default: PinnedSegments | None = None
_default_lock = threading.Lock()


def pinned_segments() -> PinnedSegments:
    """Return the process's registry (made on first use; released at exit and on client close)."""
    global _default
    with _default_lock:
        if _default is None:
            _default = PinnedSegments()
            atexit.register(_default.release)
        return _default
