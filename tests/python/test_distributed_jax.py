"""Sharded rankings in a JAX multi-process job (CPU, gloo): 2 processes, each its own selector.

The same protocol as the torch suite's ``test_distributed.py``, over
``amf_selector.distributed.JaxCollectives`` (``jax.experimental.multihost_utils``): every
process's answer equals the single-host answer on the union and the numpy reference.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("jax")

from sharded_support import (  # noqa: E402
    check_answers,
    generic_case,
    pool_case,
    run_job,
    without_union,
)

WORKER = Path(__file__).with_name("jax_distributed_worker.py")


def test_jax_processes_equal_one_host(client, tmp_path):
    cases = [
        generic_case(51, [8, 11], "amf"),
        generic_case(52, [0, 13], "vtl"),
        pool_case(53, [[2, 1], [3, 2]], "amf", max_proxies=2),
    ]
    results = run_job([without_union(c) for c in cases], 2, tmp_path, WORKER)
    check_answers(client, cases, results)
