"""Where the Python client's time goes in one round trip, phase by phase.

Two measurements, both on real round trips through a running selector:

* :func:`ping_phases` and :func:`rank_phases` replay the steps of ``Client.ping()`` and
  ``Client.rank()`` (the same client methods, in the same order; keep them in step with
  ``amf_selector.client``) with a clock read between steps. Phases marked Python in
  :data:`PYTHON_PHASES` are the client's own work; the others are iceoryx2 calls (and, in
  ``wait``, the selector).
* :func:`python_overhead` alternates ``Client.ping()`` with a bare ping that makes the same
  iceoryx2 calls with nothing around them (a precomputed header copied by ``ctypes.memmove``,
  the same polling and blocking): the difference of the medians is the client's Python time
  per ping, beyond the iceoryx2 calls.
"""

from __future__ import annotations

import ctypes
import statistics
import time
from typing import Any

import iceoryx2 as iox2
import numpy as np

import amf_selector
from amf_selector import _encoding as enc
from amf_selector import _plans, _spin
from amf_selector.wire import Kind

#: Phases that are the client's own Python work (everything else is iceoryx2 or the selector).
PYTHON_PHASES = frozenset({"prepare", "plan", "padding", "copy", "header", "decode"})
WARMUP = 200


class _Laps:
    """Times the consecutive steps of a round trip: ``lap(name)`` ends the step ``name``."""

    def __init__(self) -> None:
        self.samples: dict[str, list[int]] = {}
        self._round: list[tuple[str, int]] = []
        self._last = 0

    def start(self) -> None:
        self._round.clear()
        self._last = time.perf_counter_ns()

    def lap(self, name: str) -> None:
        now = time.perf_counter_ns()
        self._round.append((name, now - self._last))
        self._last = now

    def end(self, keep: bool) -> None:
        """Keep this round's laps (or drop them: warm-up)."""
        if keep:
            for name, ns in self._round:
                self.samples.setdefault(name, []).append(ns)

    def summary(self) -> dict[str, Any]:
        """Per-phase medians (µs), their Python total and the total of all phases."""
        phases = {name: statistics.median(ns) / 1e3 for name, ns in self.samples.items()}
        python = sum(us for name, us in phases.items() if name in PYTHON_PHASES)
        return {"phases_us": phases, "python_us": python, "total_us": sum(phases.values())}


def _send_and_decode(
    client: amf_selector.Client,
    laps: _Laps,
    uninit: Any,
    plan: _plans.RequestPlan,
    kind: Kind,
) -> None:
    """Take the steps of ``Client._send``, timing each."""
    request_id = client._next_request_id()
    plan.write_header(client._memory.request_header(uninit.user_header_ptr), request_id)
    laps.lap("header")
    pending = uninit.assume_init().send()
    client._notifier.notify()
    laps.lap("send")
    response = client._wait(pending, request_id, time.perf_counter())
    laps.lap("wait")
    client._decode(kind, response, request_id, 0.0)
    laps.lap("decode")
    response.delete()
    pending.delete()
    laps.lap("release")


def ping_phases(client: amf_selector.Client, reps: int) -> dict[str, Any]:
    """Median µs of each phase of ``client.ping()`` (no payload)."""
    laps = _Laps()
    for i in range(WARMUP + reps):
        laps.start()
        plan = client._ping_plan(0)
        laps.lap("plan")
        client._ensure_connected()
        laps.lap("connected")
        uninit = client._client.loan_slice_uninit(plan.payload.n_words)
        laps.lap("loan")
        plan.payload.zero_padding(client._memory.at(uninit.payload_ptr, plan.payload.loan_bytes))
        laps.lap("padding")
        _send_and_decode(client, laps, uninit, plan, Kind.PING)
        laps.end(keep=i >= WARMUP)
    return laps.summary()


def small_request(
    tasks: int = 4, rows: int = 32, dim: int = 16, seed: int = 0
) -> dict[str, np.ndarray]:
    """Return a small ``rank`` request as a producer would pass it (f32 rows, int64 ids)."""
    rng = np.random.default_rng(seed)
    blocks = tasks
    return {
        "targets": rng.standard_normal((rows, dim), dtype=np.float32),
        "candidates": rng.standard_normal((rows, dim), dtype=np.float32),
        "candidate_block": np.repeat(np.arange(blocks), rows // blocks),
        "block_task": np.arange(blocks),
    }


def rank_phases(client: amf_selector.Client, reps: int, request: dict[str, Any]) -> dict[str, Any]:
    """Median µs of each phase of ``client.rank(**request)`` (objective ``amf``, B = 1)."""
    laps = _Laps()
    for i in range(WARMUP + reps):
        laps.start()
        arrays = enc.prepare_arrays(request)
        params = _plans.params(
            objective="amf",
            noise_var=None,
            prior_var=None,
            normalize=True,
            batch_size=1,
            seed=0,
            n_tasks=enc.default_n_tasks(arrays),
        )
        laps.lap("prepare")
        shapes = tuple([(name, array.shape) for name, array in arrays.items()])
        plan = client._plans.request(Kind.RANK, shapes, params)
        laps.lap("plan")
        client._ensure_connected()
        laps.lap("connected")
        uninit = client._client.loan_slice_uninit(plan.payload.n_words)
        laps.lap("loan")
        address = uninit.payload_ptr
        plan.payload.zero_padding(client._memory.at(address, plan.payload.loan_bytes))
        enc.copy_arrays(client._memory.sections(address, plan.payload), arrays)
        laps.lap("copy")
        _send_and_decode(client, laps, uninit, plan, Kind.RANK)
        laps.end(keep=i >= WARMUP)
    return laps.summary()


def _bare_ping(client: amf_selector.Client, header: bytes, spin: _spin.SpinWindow) -> float:
    """One ping with only the iceoryx2 calls ``Client.ping()`` makes; returns its seconds."""
    start = time.perf_counter()
    client._service.dynamic_config.number_of_servers  # noqa: B018 - the client's liveness call
    uninit = client._client.loan_slice_uninit(1)
    ctypes.memset(uninit.payload_ptr, 0, 8)
    ctypes.memmove(uninit.user_header_ptr, header, len(header))
    pending = uninit.assume_init().send()
    client._notifier.notify()
    response = spin.poll(pending.receive)
    while response is None:
        client._listener.timed_wait(iox2.Duration.from_secs_f64(0.25))
        response = pending.receive()
    response.user_header_ptr  # noqa: B018 - the client reads the answer's header there
    response.delete()
    pending.delete()
    return time.perf_counter() - start


def python_overhead(client: amf_selector.Client, reps: int) -> dict[str, float]:
    """Median µs of ``client.ping()``, of a bare ping, and their difference (alternated)."""
    header = client._ping_plan(0).header
    spin = _spin.SpinWindow(client.spin_us * 1e-6)
    full, bare = [], []
    clock = time.perf_counter
    for i in range(WARMUP + reps):
        start = clock()
        client.ping()
        a = clock() - start
        b = _bare_ping(client, header, spin)
        if i >= WARMUP:
            full.append(a)
            bare.append(b)
    full_us = statistics.median(full) * 1e6
    bare_us = statistics.median(bare) * 1e6
    return {"client_ping_us": full_us, "bare_ping_us": bare_us, "python_us": full_us - bare_us}
