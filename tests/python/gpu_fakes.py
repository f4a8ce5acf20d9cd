"""Stand-ins for the CUDA runtime, to test the bookkeeping of ``amf_selector.gpu`` on a CPU.

* :class:`CountingRegistrar` counts registrations and keeps the set of live ones, refusing (as
  CUDA does) a range that overlaps one already registered and an unregister of a pointer that is
  not registered; it can refuse or be interrupted on demand.
* :class:`FakeBinding` runs the copies of :class:`~amf_selector.gpu.PinnedCopy` *late*: a copy is
  queued on its stream and happens only when an event after it is waited for or the stream is
  synchronised, as an asynchronous copy would. A copy step that forgot to wait would leave rows
  unwritten, which the tests see. It also checks that every piece lies in one live registration
  and counts the chunks in flight.
* :class:`FakeDeviceArray` is a numpy array that says it lives on a CUDA device (DLPack's device
  type 2), for the code paths that look at where rows live.
* :class:`SharedFile` is a shared mapping of a file of our own in ``/dev/shm`` (a segment the test
  can unmap behind the registry's back), :func:`small_loan` a loan of ``rows`` targets.

Used by tests/python and tests/torch (whose conftest puts this directory on ``sys.path``).
These fakes only stand in for the driver; the real registration and copies are tested on a GPU
(tests/torch/test_gpu_copy.py).
"""

from __future__ import annotations

import mmap
import os
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from amf_selector.gpu import RegistrationRefused


class CountingRegistrar:
    """A registrar that records what it is asked (no driver involved)."""

    name = "counting"

    def __init__(self, *, refuse: str | None = None, interrupt_after_register: bool = False):
        self.refuse = refuse
        self.interrupt_after_register = interrupt_after_register
        self.live: dict[int, int] = {}
        self.calls: list[tuple[str, int, int]] = []

    @property
    def registers(self) -> int:
        """How many registrations were made."""
        return sum(1 for call in self.calls if call[0] == "register")

    @property
    def unregisters(self) -> int:
        """How many registrations were undone."""
        return sum(1 for call in self.calls if call[0] == "unregister")

    def register(self, ptr: int, nbytes: int) -> None:
        """Record a registration (refusing overlaps, as cudaHostRegister does)."""
        if self.refuse is not None:
            raise RegistrationRefused(self.refuse)
        for start, size in self.live.items():
            if ptr < start + size and start < ptr + nbytes:
                raise RegistrationRefused("cudaErrorHostMemoryAlreadyRegistered")
        self.live[ptr] = nbytes
        self.calls.append(("register", ptr, nbytes))
        if self.interrupt_after_register:
            raise KeyboardInterrupt

    def unregister(self, ptr: int) -> None:
        """Record that a registration was undone."""
        if ptr not in self.live:
            raise RegistrationRefused("cudaErrorHostMemoryNotRegistered")
        nbytes = self.live.pop(ptr)
        self.calls.append(("unregister", ptr, nbytes))

    def covers(self, addr: int, nbytes: int) -> bool:
        """Whether ``[addr, addr + nbytes)`` lies inside one live registration."""
        return any(s <= addr and addr + nbytes <= s + n for s, n in self.live.items())


@dataclass
class FakeDeviceArray:
    """A host array standing in for a chunk in CUDA memory."""

    data: np.ndarray

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the chunk."""
        return self.data.shape

    def __dlpack_device__(self) -> tuple[int, int]:
        """Report a CUDA device (DLPack's kDLCUDA)."""
        return 2, 0

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        """Transfer to the host, blocking (``np.asarray``), as a JAX array does."""
        return self.data if dtype is None else self.data.astype(dtype)


@dataclass
class FakeStream:
    """Copies queued and not yet done, in order."""

    queue: list[tuple[np.ndarray, np.ndarray, int]] = field(default_factory=list)
    chunks_enqueued: int = 0


@dataclass(frozen=True)
class FakeEvent:
    """An event after the first ``position`` queued copies of a stream."""

    stream: FakeStream
    chunk: int


class FakeBinding:
    """The runtime calls of PinnedCopy, with copies that happen late."""

    name = "fake"

    def __init__(self, registrar: CountingRegistrar | None = None) -> None:
        self.registrar = registrar or CountingRegistrar()
        self.stream = FakeStream()
        self.producer_waits = 0
        self.max_chunks_in_flight = 0
        self.pieces: list[tuple[int, int]] = []
        self.uncovered: list[tuple[int, int]] = []

    def flat(self, rows: Any) -> np.ndarray:
        """Return a flat float32 view of the rows (a fake device array, tensor or array)."""
        data = rows.data if isinstance(rows, FakeDeviceArray) else np.asarray(rows)
        assert data.dtype == np.float32
        return data.reshape(-1)

    def side_stream(self, flat: Any) -> FakeStream:
        """Return the one stream."""
        return self.stream

    def after_producer(self, stream: FakeStream, flat: Any) -> None:
        """Count the waits for the producer (one per chunk)."""
        self.producer_waits += 1

    def copy_to_host(self, dst: np.ndarray, src: np.ndarray, stream: FakeStream) -> None:
        """Queue a copy; it happens when a later event is waited for."""
        addr = int(dst.ctypes.data)
        self.pieces.append((addr, dst.nbytes))
        if not self.registrar.covers(addr, dst.nbytes):
            self.uncovered.append((addr, dst.nbytes))
        in_flight = {chunk for _, _, chunk in stream.queue} | {stream.chunks_enqueued}
        self.max_chunks_in_flight = max(self.max_chunks_in_flight, len(in_flight))
        stream.queue.append((dst, src, stream.chunks_enqueued))

    def record(self, stream: FakeStream) -> FakeEvent:
        """Mark the end of a chunk's copies."""
        event = FakeEvent(stream, stream.chunks_enqueued)
        stream.chunks_enqueued += 1
        return event

    def wait(self, event: FakeEvent) -> None:
        """Do the queued copies up to the event."""
        queue = event.stream.queue
        while queue and queue[0][2] <= event.chunk:
            dst, src, _ = queue.pop(0)
            np.copyto(dst, src)

    def synchronize(self, stream: FakeStream) -> None:
        """Do every queued copy."""
        while stream.queue:
            dst, src, _ = stream.queue.pop(0)
            np.copyto(dst, src)


class SharedFile:
    """A shared mapping of a new file in ``/dev/shm`` as float32 rows; ``close`` unmaps it."""

    def __init__(self, nbytes: int, width: int = 256) -> None:
        self.path = f"/dev/shm/amf-pytest-gpu-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, nbytes)
            self.map = mmap.mmap(fd, nbytes)
        finally:
            os.close(fd)
        self.view = np.frombuffer(self.map, np.float32).reshape(-1, width)

    def close(self) -> None:
        """Unmap and remove the file (drop every view of it first)."""
        del self.view
        self.map.close()
        os.unlink(self.path)


def small_loan(client: Any, rows: int, dim: int) -> Any:
    """Loan a request of ``rows`` targets (and 8 candidates in 2 blocks of 2 tasks)."""
    return client.loan(n_targets=rows, n_candidates=8, dim=dim, n_blocks=2, n_tasks=2)
