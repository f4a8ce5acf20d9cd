"""One rank of a sharded-ranking test job: ``python distributed_worker.py CASES OUT``.

Started by ``test_distributed.py`` once per rank, like ``torchrun`` would (``RANK``,
``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``): it joins a gloo group over loopback, connects
to its own selector (``AMF_INSTANCE``), runs every case of the pickled case list through
``amf_selector.distributed`` (``tests/python/sharded_support.py``) and pickles what each
returned or raised to ``OUT/rank<r>.pkl``.

``AMF_FAULT`` makes this rank misbehave mid-ranking, at its ``AMF_FAULT_AT``-th collective:
``kill-selector`` (SIGKILL to ``AMF_SELECTOR_PID``), ``restart-selector`` (SIGKILL, then a new
selector of the same instance from ``AMF_SELECTOR_BIN``) or ``exit`` (this rank dies).
"""

from __future__ import annotations

import datetime
import os
import pickle
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch.distributed as dist

import amf_selector
from amf_selector import distributed

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))
from sharded_support import run_cases  # noqa: E402


class FaultyCollectives(distributed.TorchCollectives):
    """The group's collectives, with a fault injected before the ``at``-th all-gather."""

    def __init__(self, fault: str, at: int, timeout: float) -> None:
        super().__init__(timeout=timeout)
        self.fault = fault
        self.at = at
        self.calls = 0

    def all_gather(self, array: np.ndarray) -> np.ndarray:
        """Count the call (and inject the fault at the chosen one), then gather."""
        self.calls += 1
        if self.calls == self.at:
            inject(self.fault)
        return super().all_gather(array)


def inject(fault: str) -> None:
    """Do what ``fault`` says, now."""
    if fault == "exit":
        os._exit(17)
    pid = int(os.environ["AMF_SELECTOR_PID"])
    os.kill(pid, signal.SIGKILL)
    if fault == "restart-selector":
        log = open(os.environ["AMF_SELECTOR_LOG"], "ab")  # noqa: SIM115 (lives with the selector)
        proc = subprocess.Popen(
            [os.environ["AMF_SELECTOR_BIN"], "serve", "--instance", os.environ["AMF_INSTANCE"]],
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
        )
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("ready"), line
        Path(os.environ["AMF_RESTARTED_PID_FILE"]).write_text(str(proc.pid))


def main() -> None:
    cases_path, out = Path(sys.argv[1]), Path(sys.argv[2])
    timeout = float(os.environ.get("AMF_COLLECTIVE_TIMEOUT", "30"))
    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=timeout))
    rank = dist.get_rank()
    cases = pickle.loads(cases_path.read_bytes())
    fault = os.environ.get("AMF_FAULT")
    coll: Any = (
        FaultyCollectives(fault, int(os.environ["AMF_FAULT_AT"]), timeout)
        if fault
        else distributed.TorchCollectives(timeout=timeout)
    )
    with amf_selector.Client(os.environ["AMF_INSTANCE"], timeout=timeout) as client:
        results = run_cases(client, cases, rank, coll)
    (out / f"rank{rank}.pkl").write_bytes(pickle.dumps(results))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
