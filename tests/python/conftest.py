"""Fixtures: the real selector binary, started as a subprocess per session (or per test)."""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from selector_support import (  # the shared fixtures are imported to register them
    EXIT_TIMEOUT,
    READY_TIMEOUT,
    REPO,
    RunningSelector,
    Selector,
    client,
    running_selector,
    selector,
    selector_binary,
    start_selector,
    stop_and_check,
    unique_instance,
)

__all__ = [
    "EXIT_TIMEOUT",
    "READY_TIMEOUT",
    "REPO",
    "RunningSelector",
    "Selector",
    "selector_binary",
    "start_selector",
    "stop_and_check",
    "client",
    "running_selector",
    "selector",
    "unique_instance",
]


@pytest.fixture(scope="session")
def selector_bin() -> Path:
    """Return the selector binary (fails with a build hint when missing)."""
    return selector_binary()


@pytest.fixture
def fresh_selector(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningSelector]:
    """Yield a selector of its own, for tests that stop, pause or kill it."""
    selector = start_selector(tmp_path_factory, tag="pytest-own")
    yield selector
    if selector.proc.poll() is None:
        os.kill(selector.proc.pid, signal.SIGCONT)
    stop_and_check(selector)


@pytest.fixture(scope="session")
def python_exe() -> str:
    """Return the interpreter running the suite (with amf_selector installed)."""
    return sys.executable
