"""The real selector as a subprocess, for pytest suites (tests/python and tests/torch).

Each suite's ``conftest.py`` imports the session fixtures (``running_selector``, ``selector``,
``client``) from here, which registers them, so the two suites (run by different virtual
environments) share one copy of this code.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

import amf_selector

REPO = Path(__file__).resolve().parents[2]
READY_TIMEOUT = 30.0
EXIT_TIMEOUT = 10.0


def selector_binary() -> Path:
    """Return the selector binary: ``$AMF_SELECTOR_BIN`` or ``target/release/amf-selector``."""
    path = Path(os.environ.get("AMF_SELECTOR_BIN", REPO / "target" / "release" / "amf-selector"))
    if not path.is_file() or not os.access(path, os.X_OK):
        pytest.fail(
            f"selector binary {path} is missing: run `cargo build --release` in {REPO} "
            "(or point AMF_SELECTOR_BIN at a built amf-selector)",
            pytrace=False,
        )
    return path


def unique_instance(tag: str = "pytest") -> str:
    """Return a fresh instance name, so parallel runs never share services."""
    return f"{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


class RunningSelector:
    """A ``amf-selector serve --instance NAME`` subprocess."""

    def __init__(
        self, binary: Path, instance: str, log_dir: Path, extra_args: tuple[str, ...] = ()
    ) -> None:
        self.binary = binary
        self.instance = instance
        self.stderr_path = log_dir / f"{instance}.stderr.log"
        self.stdout_lines: list[str] = []
        self._ready = threading.Event()
        self._stderr = open(self.stderr_path, "w+b")  # closed in stop()
        self.proc = subprocess.Popen(
            [str(binary), "serve", "--instance", instance, *extra_args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            bufsize=1,
        )
        self._reader = threading.Thread(target=self._read_stdout, daemon=True)
        self._reader.start()

    def _read_stdout(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.stdout_lines.append(line.rstrip("\n"))
            if line.startswith("ready"):
                self._ready.set()

    def stderr_text(self) -> str:
        """Return what the selector logged so far."""
        self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    def wait_ready(self, timeout: float = READY_TIMEOUT) -> None:
        """Wait for the ``ready`` line or a successful client connection; fail otherwise."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._ready.wait(0.1):
                return
            if self.proc.poll() is not None:
                pytest.fail(
                    f"selector exited with {self.proc.returncode} before it was ready;\n"
                    f"stdout: {self.stdout_lines}\nstderr:\n{self.stderr_text()}",
                    pytrace=False,
                )
            try:
                with amf_selector.Client(self.instance, connect_timeout=0.0):
                    return
            except amf_selector.SelectorNotRunning:
                pass
        self.proc.kill()
        pytest.fail(
            f"selector printed no `ready` line within {timeout} s;\nstdout: {self.stdout_lines}\n"
            f"stderr:\n{self.stderr_text()}",
            pytrace=False,
        )

    def stop(self) -> int | None:
        """SIGTERM the selector and return its exit status (None if it had to be killed)."""
        code: int | None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                code = self.proc.wait(EXIT_TIMEOUT)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                code = None
        else:
            code = self.proc.returncode
        self._reader.join(timeout=2)
        self._stderr.close()
        return code


def start_selector(tmp_path_factory: pytest.TempPathFactory, tag: str = "pytest"):
    """Start a selector on a fresh instance and wait until it serves."""
    selector = RunningSelector(
        selector_binary(), unique_instance(tag), tmp_path_factory.mktemp("selector")
    )
    selector.wait_ready()
    return selector


def stop_and_check(selector: RunningSelector) -> None:
    """Stop a selector and fail unless it exited 0 within the timeout."""
    code = selector.stop()
    if code != 0:
        pytest.fail(
            f"selector {selector.instance} did not exit 0 within {EXIT_TIMEOUT} s of SIGTERM "
            f"(status {code});\nstderr:\n{selector.stderr_path.read_text(errors='replace')}",
            pytrace=False,
        )


class Selector:
    """``amf-selector serve`` with extra arguments (a config, the fault-injection hook)."""

    def __init__(self, instance: str, log_dir: Path, *args: str, config: str | None = None):
        self.instance = instance
        command = [str(selector_binary()), "serve", "--instance", instance, *args]
        if config is not None:
            path = log_dir / f"{instance}.toml"
            path.write_text(config)
            command += ["--config", str(path)]
        self.stderr_path = log_dir / f"{instance}.stderr.log"
        self._stderr = open(self.stderr_path, "wb")  # closed in stop()
        self.proc = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=self._stderr, text=True, bufsize=1
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("ready"):
            self.stop()
            pytest.fail(f"selector did not start: {line!r}\n{self.stderr_path.read_text()}")

    def stop(self) -> None:
        """SIGTERM the selector (SIGKILL after 10 s) and close its log."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()


@pytest.fixture(scope="session")
def running_selector(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningSelector]:
    """One selector for the whole session."""
    selector = start_selector(tmp_path_factory)
    yield selector
    stop_and_check(selector)


@pytest.fixture(scope="session")
def selector(running_selector: RunningSelector) -> str:
    """Return the instance name of the session's selector."""
    return running_selector.instance


@pytest.fixture(scope="session")
def client(selector: str) -> Iterator[amf_selector.Client]:
    """Yield a client of the session's selector."""
    with amf_selector.Client(selector, timeout=60.0) as c:
        yield c
