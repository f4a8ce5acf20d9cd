"""Which memory mapping of this process holds an address (Linux ``/proc/self/maps``).

Registering host memory with CUDA pins its pages, so :mod:`~amf_selector.gpu.segments` must
know what it registers: the shared file mapping (an iceoryx2 data segment in ``/dev/shm``) that
holds a loan's view, its extent (registration stays inside it) and its identity (to notice that it
was unmapped, or replaced by another file mapped at the same addresses, before trusting a
registration made earlier).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["Mapping", "find_mapping", "overlapping", "parse_maps", "read_maps", "still_mapped"]

_MAPS = "/proc/self/maps"
_MAP_FILES = "/proc/self/map_files"


@dataclass(frozen=True)
class Mapping:
    """One line of ``/proc/self/maps``: a range of virtual memory and what backs it.

    Attributes
    ----------
    start, end : int
        Addresses of the first byte and one past the last byte (page-aligned).
    perms : str
        ``rwxp`` / ``rw-s``: readable, writable, executable, private (``p``) or shared (``s``).
    offset : int
        Offset of ``start`` in the backing file.
    inode : int
        Inode of the backing file (0 for anonymous memory).
    path : str
        The backing file (``""`` for anonymous memory, ``[heap]`` and the like for the kernel's
        named regions; a removed file ends in ``" (deleted)"``).
    """

    start: int
    end: int
    perms: str
    offset: int
    inode: int
    path: str

    @property
    def size(self) -> int:
        """Bytes mapped."""
        return self.end - self.start

    @property
    def shared(self) -> bool:
        """Whether writes reach the backing object (``MAP_SHARED``), as shared memory needs."""
        return self.perms[3:4] == "s"

    @property
    def writable(self) -> bool:
        """Whether the mapping is writable."""
        return self.perms[1:2] == "w"

    @property
    def file_backed(self) -> bool:
        """Whether a file (e.g. one in ``/dev/shm``) backs the mapping."""
        return self.inode != 0 and self.path.startswith("/")

    def contains(self, addr: int, nbytes: int) -> bool:
        """Whether ``[addr, addr + nbytes)`` lies inside the mapping."""
        return self.start <= addr and addr + nbytes <= self.end


def parse_maps(text: str) -> list[Mapping]:
    """Parse the text of ``/proc/PID/maps`` (lines ``start-end perms offset dev inode path``)."""
    mappings = []
    for line in text.splitlines():
        fields = line.split(maxsplit=5)
        if len(fields) < 5:
            continue
        start, _, end = fields[0].partition("-")
        mappings.append(
            Mapping(
                start=int(start, 16),
                end=int(end, 16),
                perms=fields[1],
                offset=int(fields[2], 16),
                inode=int(fields[4]),
                path=fields[5].strip() if len(fields) > 5 else "",
            )
        )
    return mappings


def read_maps() -> list[Mapping]:
    """Return this process's mappings (empty where ``/proc/self/maps`` does not exist)."""
    try:
        with open(_MAPS) as f:
            return parse_maps(f.read())
    except OSError:
        return []


def find_mapping(addr: int, nbytes: int, mappings: Sequence[Mapping]) -> Mapping | None:
    """Return the one mapping that holds all of ``[addr, addr + nbytes)``, or None."""
    for mapping in mappings:
        if mapping.contains(addr, max(nbytes, 1)):
            return mapping
    return None


def overlapping(addr: int, nbytes: int, mappings: Sequence[Mapping]) -> list[Mapping]:
    """Return the mappings that hold some byte of ``[addr, addr + nbytes)``, in address order.

    A private buffer can span several mappings: the kernel keeps adjacent anonymous regions
    apart when their flags differ, as in a process with CUDA's own mappings (seen on a GPU
    machine for a plain numpy array), so the reason for refusing it must not depend on it
    lying in one.
    """
    end = addr + max(nbytes, 1)
    return sorted((m for m in mappings if m.start < end and addr < m.end), key=lambda m: m.start)


def still_mapped(mapping: Mapping) -> bool | None:
    """Whether ``mapping`` is still mapped at the same addresses to the same file.

    One ``readlink`` of ``/proc/self/map_files/START-END`` (no need to read and parse the whole
    maps file before each write): the link exists only while a mapping has exactly that extent,
    and names its file. A segment unmapped, or another file mapped over the same addresses,
    answers False. None: this process cannot tell (no such directory, or not allowed to read it);
    the caller then checks against :func:`read_maps`.
    """
    try:
        target = os.readlink(f"{_MAP_FILES}/{mapping.start:x}-{mapping.end:x}")
    except FileNotFoundError:
        return False if os.path.isdir(_MAP_FILES) else None
    except OSError:
        return None
    return target == mapping.path
