"""One process of a sharded-ranking test job over JAX: ``jax_distributed_worker.py CASES OUT``.

Started by ``test_distributed_jax.py`` once per process (``RANK``, ``WORLD_SIZE``,
``MASTER_ADDR``, ``MASTER_PORT``): it joins a JAX multi-process job on the CPU (gloo
collectives), connects to its own selector (``AMF_INSTANCE``), runs the pickled cases through
``amf_selector.distributed`` with ``JaxCollectives`` and pickles what each returned or raised to
``OUT/rank<r>.pkl``.
"""

from __future__ import annotations

import os
import pickle
import sys
from pathlib import Path

import jax

import amf_selector
from amf_selector.distributed import JaxCollectives

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sharded_support import run_cases  # noqa: E402


def main() -> None:
    """Join the job, run the cases, write the results."""
    cases_path, out = Path(sys.argv[1]), Path(sys.argv[2])
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=f"{os.environ['MASTER_ADDR']}:{os.environ['MASTER_PORT']}",
        num_processes=int(os.environ["WORLD_SIZE"]),
        process_id=int(os.environ["RANK"]),
    )
    rank = jax.process_index()
    cases = pickle.loads(cases_path.read_bytes())
    with amf_selector.Client(os.environ["AMF_INSTANCE"], timeout=60.0) as client:
        results = run_cases(client, cases, rank, JaxCollectives())
    (out / f"rank{rank}.pkl").write_bytes(pickle.dumps(results))
    jax.distributed.shutdown()


if __name__ == "__main__":
    main()
