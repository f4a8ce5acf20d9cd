"""``amf_selector.selector_process``: a selector owned by a script, started and stopped."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import amf_selector
from helpers import assert_agrees, proc_stat_fields, separated_request


def test_a_script_owned_selector_serves_and_stops(selector_bin: Path):
    request, ref = separated_request(31)
    with amf_selector.selector_process(selector_bin, config="[engine]\nthreads = 1\n") as name:
        with amf_selector.Client(name, timeout=60.0) as client:
            assert_agrees(client.rank(**request), ref)
    # Stopped with SIGTERM on leaving the block: the instance is gone.
    with pytest.raises(amf_selector.SelectorNotRunning):
        amf_selector.Client(name, connect_timeout=0.0)


def test_a_bad_configuration_is_reported_with_the_selector_log(selector_bin: Path):
    with pytest.raises(RuntimeError, match="engine.threads"):
        with amf_selector.selector_process(selector_bin, config="[engine]\nthreads = 0\n"):
            pass


def test_a_missing_binary_names_the_build_command(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="cargo build --release"):
        with amf_selector.selector_process(tmp_path / "amf-selector"):
            pass


def test_the_default_binary_honours_the_environment(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("AMF_SELECTOR_BIN", str(tmp_path / "x"))
    assert amf_selector.default_selector_binary() == tmp_path / "x"


def _children(pid: int) -> set[int]:
    """Return the processes whose parent is ``pid``."""
    found: set[int] = set()
    for entry in Path("/proc").glob("[0-9]*"):
        fields = proc_stat_fields(entry.name)
        if fields is not None and int(fields[1]) == pid:
            found.add(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    """Return whether ``pid`` runs (a zombie nobody has reaped yet counts as ended)."""
    fields = proc_stat_fields(pid)
    return fields is not None and fields[0] != "Z"


def test_sigterm_to_a_demo_stops_its_selector_and_workers(tmp_path: Path, selector_bin: Path):
    """A demo ended by SIGTERM (a job scheduler's stop) leaves no selector or worker behind."""
    demo = subprocess.Popen(
        [sys.executable, "-m", "amf_selector.demo.integrator", "--out", str(tmp_path / "out")]
        + ["--selector-bin", str(selector_bin), "--coverage", "2", "--seeds", "4"]
        + ["--rounds", "20", "--workers", "2", "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        children: set[int] = set()
        # The selector and the two rollout workers (plus the pool's manager process).
        while len(children) < 3 and time.monotonic() < deadline and demo.poll() is None:
            children |= _children(demo.pid)
            time.sleep(0.05)
        assert demo.poll() is None, demo.stderr.read() if demo.stderr else ""
        assert len(children) >= 3, f"children seen: {children}"
        demo.send_signal(signal.SIGTERM)
        assert demo.wait(timeout=60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 15
        while any(_alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [c for c in children if _alive(c)], "children outlived the demo"
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
