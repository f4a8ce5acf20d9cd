"""The collectives of a sharded ranking over a JAX multi-process job."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["JaxCollectives"]


class JaxCollectives:
    """:class:`~amf_selector.distributed.Collectives` over the processes of a JAX job.

    Call ``jax.distributed.initialize(coordinator_address, num_processes, process_id)`` on
    every process first (on CPUs, after ``jax.config.update(
    "jax_cpu_collectives_implementation", "gloo")``), then pass ``group=JaxCollectives()`` to
    :func:`amf_selector.distributed.rank` or :func:`~amf_selector.distributed.rank_pool`.

    Every collective is one ``jax.experimental.multihost_utils.process_allgather``: the arrays
    travel as 32-bit words (JAX without ``jax_enable_x64`` would round float64 to float32), and
    sums and maxima are taken here over the gathered values in process order, so that every
    process computes the same bits.
    """

    def __init__(self) -> None:
        import jax
        from jax.experimental import multihost_utils

        self._gather = multihost_utils.process_allgather
        self.rank = int(jax.process_index())
        self.size = int(jax.process_count())

    def all_gather(self, array: np.ndarray) -> np.ndarray:
        """Return every process's ``array``, stacked in process order."""
        a = np.ascontiguousarray(array)
        raw = a.reshape(-1).view(np.uint8)
        padded = np.zeros(-(-raw.size // 4) * 4, dtype=np.uint8)
        padded[: raw.size] = raw
        words: Any = self._gather(padded.view(np.uint32))
        stacked = np.asarray(words).reshape(self.size, -1).view(np.uint8)[:, : raw.size]
        return np.ascontiguousarray(stacked).view(a.dtype).reshape(self.size, *a.shape)

    def all_reduce(self, array: np.ndarray, op: str) -> np.ndarray:
        """Return the elementwise sum or maximum of every process's float64 ``array``."""
        gathered = self.all_gather(np.asarray(array, dtype=np.float64))
        out = gathered[0].copy()
        for part in gathered[1:]:
            out = out + part if op == "sum" else np.maximum(out, part)
        return out
