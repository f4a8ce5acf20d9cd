"""Shared pieces of the end-to-end benchmarks: a selector process, its memory, the machine."""

from __future__ import annotations

import os
import platform
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BINARY = ROOT / "target/release/amf-selector"
DEFAULT_BENCH_BINARY = ROOT / "target/release/examples/w1_bench"


def load_average() -> str:
    """Return the 1/5/15-minute load averages as one string.

    Returns
    -------
    str
        ``"1.23 0.98 0.75"``, or ``""`` where /proc/loadavg is unreadable.
    """
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return ""


def machine() -> dict[str, Any]:
    """Describe the machine the numbers were taken on.

    Returns
    -------
    dict
        CPU model, logical CPUs, CPUs this process may run on (``taskset``), kernel.
    """
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": model,
        "logical_cpus": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "kernel": platform.release(),
        "python": platform.python_version(),
    }


def proc_status(pid: int) -> dict[str, int]:
    """Read the memory fields of ``/proc/PID/status`` in bytes.

    Parameters
    ----------
    pid : int
        Process id.

    Returns
    -------
    dict
        ``VmRSS``, ``VmHWM``, ``RssAnon``, ``RssFile``, ``RssShmem`` (bytes) where present.
    """
    out: dict[str, int] = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile", "RssShmem"):
            out[key] = int(rest.split()[0]) * 1024
    return out


def cpu_seconds(pid: int) -> float:
    """Return the CPU seconds (user + system, all threads) a process has used so far.

    Parameters
    ----------
    pid : int
        Process id.

    Returns
    -------
    float
        utime + stime of ``/proc/PID/stat`` in seconds.
    """
    rest = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


def reset_peak_rss(pid: int) -> bool:
    """Reset VmHWM of ``pid`` to its current resident set (Linux ``clear_refs`` 5).

    Parameters
    ----------
    pid : int
        Process id (same user, or root).

    Returns
    -------
    bool
        Whether the reset was accepted.
    """
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
        return True
    except OSError:
        return False


class AnonSampler:
    """Sample ``RssAnon`` of a process in a background thread and keep the maximum.

    Parameters
    ----------
    pid : int
        Process to watch.
    interval : float, optional
        Seconds between samples (default 2 ms).
    """

    def __init__(self, pid: int, interval: float = 0.002) -> None:
        self.pid = pid
        self.interval = interval
        self.peak = 0
        self.samples = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.peak = max(self.peak, proc_status(self.pid).get("RssAnon", 0))
                self.samples += 1
            except OSError:
                return
            time.sleep(self.interval)

    def __enter__(self) -> AnonSampler:
        """Start sampling."""
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop sampling."""
        self._stop.set()
        self._thread.join()


class Selector:
    """An ``amf-selector serve`` process on a fresh instance.

    Parameters
    ----------
    binary : Path
        The selector binary.
    instance : str
        Instance name.
    config : Path or None, optional
        A TOML configuration (``--config``).
    log : Path or None, optional
        Where the selector's log (its standard error) goes; discarded by default.
    """

    def __init__(
        self, binary: Path, instance: str, config: Path | None = None, log: Path | None = None
    ) -> None:
        cmd = [str(binary), "serve", "--instance", instance]
        if config is not None:
            cmd += ["--config", str(config)]
        self.instance = instance
        stderr = subprocess.DEVNULL if log is None else log.open("w")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True)
        if log is not None:
            stderr.close()  # the child holds its own descriptor
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("ready"):
            self.proc.kill()
            raise RuntimeError(f"selector did not start: {line!r}")

    @property
    def pid(self) -> int:
        """Process id of the selector."""
        return self.proc.pid

    def stop(self) -> None:
        """Stop the selector with SIGTERM (SIGKILL after 10 s)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> Selector:
        """Return the running selector."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop the selector."""
        self.stop()
