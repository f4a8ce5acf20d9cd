"""Spin windows on real processes: answers are the same, nothing is stranded, idling is idle.

The selector polls for ``[service] spin_us`` after each answer and the client for ``spin_us``
before blocking. These tests check what must hold whatever the timing: every request is
answered (also one sent just as the selector's window closes, whose notification its final
drain may swallow: with a one-minute clean-up tick a stranded request would time out), the
answers equal those of a selector that never polls, and a selector that stops receiving
requests stops using CPU.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

import amf_selector
from conftest import Selector, unique_instance
from helpers import assert_agrees, proc_stat_fields, separated_request

WINDOW_US = 2000


def cpu_seconds(pid: int) -> float:
    """Return the CPU seconds (user + system) a process has used."""
    fields = proc_stat_fields(pid)
    assert fields is not None, f"process {pid} has ended"
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.fixture
def spinning(tmp_path):
    selector = Selector(
        unique_instance("spin"),
        tmp_path,
        config=f"[service]\nspin_us = {WINDOW_US}\ncleanup_interval_ms = 60000\n",
    )
    yield selector
    selector.stop()


def test_requests_at_every_gap_around_the_window_are_answered(spinning):
    rng = np.random.default_rng(0)
    with amf_selector.Client(spinning.instance, timeout=10.0, spin_us=WINDOW_US) as client:
        for gap_us in rng.uniform(0, 2.5 * WINDOW_US, 150):
            time.sleep(gap_us * 1e-6)
            client.ping(int(rng.integers(0, 4096)))
    with amf_selector.Client(spinning.instance, timeout=10.0, spin_us=0) as client:
        for gap_us in rng.uniform(0, 2.5 * WINDOW_US, 50):
            time.sleep(gap_us * 1e-6)
            client.ping()


def test_answers_with_and_without_spinning_agree_with_the_reference(spinning, tmp_path):
    request, ref = separated_request(4, d=8)
    quiet = Selector(unique_instance("nospin"), tmp_path, config="[service]\nspin_us = 0\n")
    try:
        for instance, spin_us in ((spinning.instance, WINDOW_US), (quiet.instance, 0)):
            with amf_selector.Client(instance, spin_us=spin_us) as client:
                for _ in range(3):
                    assert_agrees(client.rank(**request), ref, where=f"spin_us={spin_us}")
    finally:
        quiet.stop()


def test_a_selector_that_gets_no_requests_stops_spinning(spinning):
    with amf_selector.Client(spinning.instance, spin_us=WINDOW_US) as client:
        for _ in range(500):
            client.ping()
    time.sleep(0.2)
    pid = spinning.proc.pid
    before = cpu_seconds(pid)
    time.sleep(1.0)
    used = cpu_seconds(pid) - before
    # A selector that kept polling would use about a whole core (1 s); an idle one nothing but
    # a clock tick now and then.
    assert used < 0.2, f"idle selector used {used:.2f} CPU-seconds in 1 s"
