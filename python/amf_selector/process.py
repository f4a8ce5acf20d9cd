"""Run a selector as a child process: for demos, notebooks and scripts that own their selector.

A long-running fine-tuning job normally talks to a selector started on its own
(``amf-selector serve --instance NAME``); :func:`selector_process` is for the cases where the
script should start one, use it and stop it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ._install import BINARY_NAME, checkout_root, installed_binary

__all__ = ["default_selector_binary", "exit_on_sigterm", "selector_process"]

#: Lines of the selector's log kept for the error of a failed start.
_LOG_TAIL = 50


def default_selector_binary() -> Path:
    """Return the selector binary a script should start.

    In this order: ``$AMF_SELECTOR_BIN`` (an explicit override); in a checkout of the
    repository, its ``target/release/amf-selector`` (the freshest build there); the binary
    installed with this package (``pip install amf-selector`` carries it); ``amf-selector`` on
    ``PATH``.

    Returns
    -------
    pathlib.Path
        The path found; when there is none, the path that was expected (so errors can name it).
    """
    env = os.environ.get("AMF_SELECTOR_BIN")
    if env:
        return Path(env)
    root = checkout_root()
    built = root / "target" / "release" / BINARY_NAME if root is not None else None
    if built is not None and built.is_file():
        return built
    installed = installed_binary()
    if installed is not None:
        return installed
    found = shutil.which(BINARY_NAME)
    if found:
        return Path(found)
    return built if built is not None else Path(BINARY_NAME)


def exit_on_sigterm() -> None:
    """Make SIGTERM end this process the way Ctrl-C does: by an exception that unwinds it.

    The default action of SIGTERM ends the process at once, without running ``finally``
    blocks, so the children a script started in ``with`` blocks (the selector of
    :func:`selector_process`, rollout worker pools) would outlive it. With this handler SIGTERM
    raises ``SystemExit(128 + SIGTERM)`` in the main thread, those blocks stop their children,
    and the exit status is the shell's for a terminated process. Only the command-line entry
    points call it; a library never replaces a signal handler. Does nothing outside the main
    thread or where a handler other than the default is already installed.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        return

    def _raise_system_exit(signum: int, _frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _raise_system_exit)


@contextmanager
def selector_process(
    binary: Path | None = None,
    instance: str | None = None,
    *,
    config: str | None = None,
    ready_timeout: float = 30.0,
) -> Iterator[str]:
    """Run ``amf-selector serve`` for the duration of the block.

    Parameters
    ----------
    binary : pathlib.Path, optional
        The selector executable (default: :func:`default_selector_binary`).
    instance : str, optional
        Instance name to serve (default: a fresh ``amf-<pid>-<random>``).
    config : str, optional
        TOML configuration text (see ``amf-selector print-config``), written to a temporary
        file for the selector's ``--config``.
    ready_timeout : float, optional
        Seconds to wait for its ``ready`` line.

    Yields
    ------
    str
        The instance name, for :class:`amf_selector.Client`.

    Raises
    ------
    FileNotFoundError
        If ``binary`` is not an executable file.
    RuntimeError
        If the selector exits or stays silent before it is ready (with the tail of its log).

    Examples
    --------
    >>> with selector_process() as name, amf_selector.Client(name) as client:  # doctest: +SKIP
    ...     ranking = client.rank(targets=..., candidates=..., candidate_block=..., block_task=...)
    """
    binary = binary or default_selector_binary()
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise FileNotFoundError(
            f"selector binary {binary} is missing: install the package's wheel (`pip install "
            "amf-selector`, or `pip install ./python` in a checkout, which builds it), or run "
            "`cargo build --release` in the checkout, or set AMF_SELECTOR_BIN (or pass the "
            "--instance of a running selector)"
        )
    instance = instance or f"amf-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    with tempfile.TemporaryDirectory(prefix="amf-selector-") as scratch:
        command = [str(binary), "serve", "--instance", instance]
        if config is not None:
            path = Path(scratch) / "selector.toml"
            path.write_text(config, encoding="utf-8")
            command += ["--config", str(path)]
        yield from _serve(command, instance, ready_timeout)


def _serve(command: list[str], instance: str, ready_timeout: float) -> Iterator[str]:
    """Start ``command``, wait for ``ready``, yield, then SIGTERM (SIGKILL after 10 s)."""
    proc = subprocess.Popen(
        command,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
    )
    ready = threading.Event()
    log_tail: list[str] = []

    def read_stdout() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("ready"):
                ready.set()

    def read_stderr() -> None:
        # Always drained: a selector blocked on a full stderr pipe would stop answering.
        assert proc.stderr is not None
        for line in proc.stderr:
            log_tail.append(line.rstrip("\n"))
            del log_tail[:-_LOG_TAIL]

    readers = [threading.Thread(target=f, daemon=True) for f in (read_stdout, read_stderr)]
    for reader in readers:
        reader.start()
    try:
        deadline = time.monotonic() + ready_timeout
        while not ready.wait(0.05):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(
                    f"selector {command[0]} (instance {instance}) did not become ready "
                    f"(exit status {proc.poll()}):\n" + "\n".join(log_tail)
                )
        yield instance
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for reader in readers:
            reader.join(timeout=2)
