"""Polling for an answer before blocking, and backing off while polling does not pay.

An answer that arrives while the client polls is picked up without a scheduler wake-up. A
window that catches nothing (the selector computes for longer than the window, or the machine
is oversubscribed and the selector is not running) costs a whole window of CPU on a core the
selector may want, so after such a window the next ones are skipped, twice as many after each
further miss, up to :data:`MAX_SKIPPED_WINDOWS`; a window that catches its answer resets this.
Between polls the client yields its core, so polling only uses CPU time no other thread wants.
The selector's ``[service] spin_us`` follows the same rule (``selector/src/spin.rs``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import TypeVar

__all__ = ["MAX_SKIPPED_WINDOWS", "SpinWindow"]

#: Most windows skipped after a run of windows that caught nothing.
MAX_SKIPPED_WINDOWS = 64

T = TypeVar("T")


class SpinWindow:
    """Poll for up to ``window_s`` seconds per wait, skipping windows after misses.

    Parameters
    ----------
    window_s : float
        Seconds to poll (0: never).
    """

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._backoff = 0
        self._skip = 0

    def poll(self, receive: Callable[[], T | None]) -> T | None:
        """Call ``receive`` until it returns something or the window passes.

        Returns
        -------
        object or None
            What ``receive`` returned, or None after a miss or a skipped window (then the
            caller blocks).
        """
        if not self.window_s:
            return None
        if self._skip:
            self._skip -= 1
            return None
        clock = time.perf_counter
        until = clock() + self.window_s
        while True:
            got = receive()
            if got is not None:
                self._backoff = 0
                return got
            if clock() >= until:
                break
            # Let a thread that is runnable on this core (the selector's, another client's)
            # have it; with none, this returns at once and polling goes on.
            os.sched_yield()
        self._backoff = min(max(1, 2 * self._backoff), MAX_SKIPPED_WINDOWS)
        self._skip = self._backoff
        return None
