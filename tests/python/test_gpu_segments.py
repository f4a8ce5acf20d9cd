"""The registration bookkeeping of ``amf_selector.gpu`` on real loans, with a counting registrar.

The registrar stands in for ``cudaHostRegister`` (no GPU here); the mappings, the loans and the
client's close and reconnect are real (a real selector, real iceoryx2 shared memory). The real
registration is tested on a GPU in tests/torch/test_gpu_copy.py.
"""

from __future__ import annotations

import mmap
import os
import subprocess
import sys
import textwrap
import uuid

import numpy as np
import pytest

import amf_selector
from amf_selector.gpu import CELL_BYTES, NotPinnable, PinnedSegments, read_maps, still_mapped
from amf_selector.gpu.maps import find_mapping, parse_maps
from gpu_fakes import CountingRegistrar, SharedFile, small_loan

MAPS_TEXT = """\
00400000-00452000 r-xp 00000000 08:02 173521      /usr/bin/dbus-daemon
7f0a8c000000-7f0a94000000 rw-s 00000000 00:1c 1939   /dev/shm/iox2_abc__0.data
7f0a94000000-7f0a94021000 rw-p 00000000 00:00 0
7f0a95000000-7f0a95001000 rw-s 00001000 00:1c 77     /dev/shm/name with spaces (deleted)
7ffd5d5e6000-7ffd5d607000 rw-p 00000000 00:00 0      [stack]
"""


def test_maps_lines_are_parsed_with_their_extent_sharing_and_path():
    maps = parse_maps(MAPS_TEXT)
    assert len(maps) == 5
    seg = maps[1]
    assert (seg.start, seg.end, seg.size) == (0x7F0A8C000000, 0x7F0A94000000, 128 << 20)
    assert seg.shared and seg.writable and seg.file_backed and seg.inode == 1939
    assert seg.path == "/dev/shm/iox2_abc__0.data"
    assert not maps[2].shared and not maps[2].file_backed and maps[2].path == ""
    assert maps[3].path == "/dev/shm/name with spaces (deleted)" and maps[3].offset == 0x1000
    assert not maps[4].file_backed  # [stack]
    assert find_mapping(seg.start + 100, 1000, maps) == seg
    assert find_mapping(seg.end - 10, 20, maps) is None  # runs past the end: in no one mapping
    assert find_mapping(0x10, 1, maps) is None


def _loan(client, rows=1000, dim=512):
    return small_loan(client, rows, dim)


def test_a_loan_lies_in_a_shared_file_mapping_in_dev_shm_that_unmaps_on_close(selector):
    with amf_selector.Client(selector) as client, _loan(client) as req:
        view = req.targets
        mapping = find_mapping(view.ctypes.data, view.nbytes, read_maps())
        assert mapping is not None and mapping.shared and mapping.writable
        assert mapping.file_backed and mapping.path.startswith("/dev/shm/")
        assert still_mapped(mapping) is True
    assert still_mapped(mapping) is False  # the client's port (and segment) went with close()


def _cells_of(view: np.ndarray, mapping, cell: int) -> set[int]:
    first = (view.ctypes.data - mapping.start) // cell
    last = (view.ctypes.data + view.nbytes - 1 - mapping.start) // cell
    return {mapping.start + k * cell for k in range(first, last + 1)}


def test_cells_touched_are_registered_once_per_segment_and_unregistered_on_client_close(
    selector,
):
    registrar = CountingRegistrar()
    segments = PinnedSegments()
    try:
        client = amf_selector.Client(selector, max_request_bytes=64 << 20)
        with _loan(client, rows=20_000, dim=512) as req:  # 41 MB: three cells of 16 MiB
            view = req.targets
            splits = segments.pin(view, registrar)
            mapping = segments.mappings[0]
            want = _cells_of(view, mapping, CELL_BYTES)
            assert set(registrar.live) == want and registrar.registers == len(want)
            assert all(n <= CELL_BYTES for n in registrar.live.values())
            assert all(mapping.contains(p, n) for p, n in registrar.live.items())
            # the split points are the cell starts inside the view, as offsets from its start
            inner = sorted(p - view.ctypes.data for p in want if p > view.ctypes.data)
            assert list(splits) == inner
            assert segments.pin(view, registrar) == splits and registrar.registers == len(want)
            assert segments.pin(req.candidates, registrar) == ()  # lies in a registered cell
        with _loan(client, rows=20_000, dim=512) as req:  # the next request: same segment
            segments.pin(req.targets, registrar)
            assert registrar.registers == len(want | _cells_of(req.targets, mapping, CELL_BYTES))
        # Released loans leave the segment's registration in place; closing the client does not.
        assert registrar.live and segments.pinned_bytes == sum(registrar.live.values())
        client.close()
        assert registrar.live == {} and registrar.unregisters == registrar.registers
        assert segments.pinned_bytes == 0 and segments.mappings == []
    finally:
        segments.close()


def test_a_reconnect_unregisters_the_old_segment_first(tmp_path):
    from selector_support import Selector

    instance = f"pytest-gpu-{uuid.uuid4().hex[:8]}"
    registrar = CountingRegistrar()
    segments = PinnedSegments()
    first = Selector(instance, tmp_path)
    try:
        client = amf_selector.Client(instance, connect_timeout=10.0)
        with _loan(client) as req:
            segments.pin(req.targets, registrar)
        assert registrar.registers >= 1 and registrar.live
        first.stop()
        with pytest.raises(amf_selector.SelectorNotRunning):
            with _loan(client):
                pass
        second = Selector(instance, tmp_path)
        try:
            with _loan(client) as req:  # reconnects: ports deleted, hooks run before
                assert client.reconnects == 1
                assert registrar.live == {}, "the old segment stayed registered after reconnect"
                segments.pin(req.targets, registrar)  # the new segment registers afresh
            assert registrar.live
            client.close()
            assert registrar.live == {}
        finally:
            second.stop()
    finally:
        first.stop()
        segments.close()


def test_memory_outside_shared_segments_is_refused_with_the_reason(tmp_path):
    segments = PinnedSegments(unmap_hook=False)
    registrar = CountingRegistrar()
    with pytest.raises(NotPinnable, match="private process memory"):
        segments.pin(np.zeros((1000, 64), np.float32), registrar)
    path = tmp_path / "private.bin"  # a private (copy-on-write) file mapping: not shared
    path.write_bytes(b"\0" * (1 << 20))
    with open(path, "r+b") as f, mmap.mmap(f.fileno(), 1 << 20, flags=mmap.MAP_PRIVATE) as m:
        view = np.frombuffer(m, np.float32).reshape(-1, 64)
        with pytest.raises(NotPinnable, match="private process memory"):
            segments.pin(view, registrar)
        del view
    assert registrar.calls == [] and segments.mappings == []


def test_private_memory_spanning_several_mappings_is_named_private_and_shared_gaps_are_not():
    # On a GPU machine a plain numpy array was seen to span two adjacent anonymous mappings:
    # the reason must still say "private", not that the mappings could not be read.
    arr = np.zeros((1000, 64), np.float32)
    addr, half = int(arr.ctypes.data), arr.nbytes // 2

    def two_private_halves() -> list:
        return parse_maps(
            f"{addr:x}-{addr + half:x} rw-p 00000000 00:00 0\n"
            f"{addr + half:x}-{addr + arr.nbytes:x} rw-p 00000000 00:00 0\n"
        )

    registrar = CountingRegistrar()
    segments = PinnedSegments(unmap_hook=False, maps=two_private_halves)
    with pytest.raises(NotPinnable, match="private process memory .*it spans 2 mappings"):
        segments.pin(arr, registrar)

    def two_shared_files() -> list:  # shared, but two files: no one registration can hold it
        return parse_maps(
            f"{addr:x}-{addr + half:x} rw-s 00000000 00:1c 11 /dev/shm/a\n"
            f"{addr + half:x}-{addr + arr.nbytes:x} rw-s 00000000 00:1c 12 /dev/shm/b\n"
        )

    segments = PinnedSegments(unmap_hook=False, maps=two_shared_files)
    with pytest.raises(NotPinnable, match="does not lie in one memory mapping"):
        segments.pin(arr, registrar)
    assert registrar.calls == []


def test_the_pinning_budget_and_a_refusing_driver_give_reasons_and_register_nothing():
    shm = SharedFile(8 << 20)
    try:
        registrar = CountingRegistrar()
        small = PinnedSegments(cell_bytes=1 << 20, max_pinned_bytes=4 << 20, unmap_hook=False)
        with pytest.raises(NotPinnable, match="max_pinned_bytes=4 MiB"):
            small.pin(shm.view, registrar)  # 8 cells of 1 MiB > 4 MiB
        assert registrar.calls == [] and small.mappings == []
        small.pin(shm.view[:1024], registrar)  # 1 MiB: fits
        assert registrar.registers == 1 and small.pinned_bytes == 1 << 20
        small.close()
        assert registrar.live == {}

        refusing = CountingRegistrar(refuse="cudaErrorNotSupported: operation not supported")
        segments = PinnedSegments(unmap_hook=False)
        with pytest.raises(NotPinnable, match="CUDA refused to register .*not supported"):
            segments.pin(shm.view, refusing)
        assert segments.pinned_bytes == 0
        segments.pin(shm.view, registrar)  # a later write tries again
        assert segments.pinned_bytes == 8 << 20
        segments.close()
    finally:
        shm.close()


def test_an_interrupt_during_registration_leaves_nothing_registered():
    shm = SharedFile(4 << 20)
    try:
        registrar = CountingRegistrar(interrupt_after_register=True)
        segments = PinnedSegments(cell_bytes=1 << 20, unmap_hook=False)
        with pytest.raises(KeyboardInterrupt):
            segments.pin(shm.view, registrar)
        assert registrar.registers == 1 and registrar.live == {}  # undone before re-raising
        assert segments.pinned_bytes == 0
        registrar.interrupt_after_register = False
        segments.pin(shm.view, registrar)
        assert segments.pinned_bytes == 4 << 20
        segments.close()
        assert registrar.live == {}
    finally:
        shm.close()


def test_a_segment_unmapped_behind_the_registry_is_unregistered_before_the_next_write():
    old, new = SharedFile(2 << 20), SharedFile(2 << 20)
    try:
        registrar = CountingRegistrar()
        segments = PinnedSegments(unmap_hook=False)
        segments.pin(old.view, registrar)
        old_start = segments.mappings[0].start
        old.close()  # as iceoryx2 drops a segment a loan outgrew
        segments.pin(new.view, registrar)
        assert [m.path for m in segments.mappings] == [new.path]
        assert ("unregister", old_start, 2 << 20) in registrar.calls
        segments.close()
        assert registrar.live == {}
    finally:
        new.close()


def test_process_exit_unregisters_what_the_process_registry_registered(selector):
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        import amf_selector
        from amf_selector.gpu import pinned_segments
        from gpu_fakes import CountingRegistrar, SharedFile, small_loan

        class Loud(CountingRegistrar):
            def unregister(self, ptr):
                super().unregister(ptr)
                print("unregister", ptr, flush=True)

        registrar = Loud()
        client = amf_selector.Client({selector!r})
        req = client.loan(n_targets=6000, n_candidates=8, dim=512, n_blocks=2, n_tasks=2)
        pinned_segments().pin(req.targets, registrar)
        print("registered", registrar.registers, flush=True)
        # exits with the loan held and the client open: only atexit is left to unregister
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.split("\n")
    registered = int(next(line for line in lines if line.startswith("registered")).split()[1])
    assert registered >= 1
    assert sum(line.startswith("unregister") for line in lines) == registered


def test_a_partly_registered_segment_tells_a_plain_copy_where_to_split_and_registers_nothing(
    selector,
):
    # CUDA refuses a copy that runs from a registered cell into unregistered memory (seen on an
    # H200: "invalid argument"), so a plain copy into a partly registered loan must be cut.
    registrar = CountingRegistrar()
    segments = PinnedSegments()
    try:
        with amf_selector.Client(selector, max_request_bytes=64 << 20) as client:
            with _loan(client, rows=20_000, dim=512) as req:  # three cells of 16 MiB
                view = req.targets
                assert segments.splits(view) == ()  # nothing registered: one copy is fine
                segments.pin(view[:10], registrar)  # registers the first cell only
                assert registrar.registers == 1
                mapping = segments.mappings[0]
                inner = sorted(
                    p - view.ctypes.data
                    for p in _cells_of(view, mapping, CELL_BYTES)
                    if p > view.ctypes.data
                )
                assert len(inner) >= 2
                assert list(segments.splits(view)) == inner
                assert registrar.registers == 1  # splits() registered nothing
                assert segments.splits(np.zeros((100, 512), np.float32)) == ()  # not a loan
                segments.release()
                assert segments.splits(view) == ()
    finally:
        segments.close()
