"""Throughput of last-layer embeddings in JAX: rows/s on the device and into host memory.

For each batch size, last-layer width H and method (closed form, vmap(grad)) it measures

* ``device``: the jitted torso + embedding of one batch, to ``block_until_ready`` (rows/s and
  the output bandwidth in GB/s), and
* ``to_host``: :func:`write_embeddings` of the batch into a preallocated host array in chunks of
  ``--chunk-rows`` (what a producer pays to fill a loaned shared-memory request), device compute
  and device-to-host transfer overlapped,

and prints one JSON document (also written to ``--out``). Compile time is excluded (reported
separately). Runs on any JAX backend; on a GPU::

    pip install "jax[cuda13]==0.12.1"    # NVIDIA driver >= 580; else "jax[cuda12]==0.12.0"
    python python/amf_selector/jax/bench_embeddings.py --out embeddings_gpu.json

(``jax[cuda12]==0.12.1`` does not resolve: PyPI has no jax-cuda12-pjrt 0.12.1. Any jax >= 0.11
with a CUDA plugin already installed works as well.)

Run as a script it needs only jax and numpy (it loads ``embeddings.py`` beside it directly, not
the ``amf_selector`` package, so iceoryx2 need not be installed).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _embeddings_module() -> ModuleType:
    """Import ``embeddings.py`` beside this file without importing the package."""
    if __package__:
        from . import embeddings

        return embeddings
    path = Path(__file__).with_name("embeddings.py")
    spec = importlib.util.spec_from_file_location("amf_selector_jax_embeddings", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


emb = _embeddings_module()


def _torso_params(key: jax.Array, obs_dim: int, hidden: int) -> list[dict[str, jax.Array]]:
    k1, k2 = jax.random.split(key)
    return [
        {
            "kernel": jax.random.normal(k1, (obs_dim, hidden)) / math.sqrt(obs_dim),
            "bias": jnp.zeros(hidden),
        },
        {
            "kernel": jax.random.normal(k2, (hidden, hidden)) / math.sqrt(hidden),
            "bias": jnp.zeros(hidden),
        },
    ]


def _features(params: dict[str, Any], obs: jax.Array) -> jax.Array:
    h = obs
    for layer in params["torso"]:
        h = jax.nn.relu(h @ layer["kernel"] + layer["bias"])
    return h


def _median_time(fn: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_one(
    *,
    batch: int,
    hidden: int,
    n_actions: int,
    obs_dim: int,
    method: str,
    label: str,
    chunk_rows: int,
    repeats: int,
    to_host: bool,
) -> dict[str, Any]:
    """Measure one configuration; returns a JSON-able record."""
    key = jax.random.key(0)
    params = {
        "torso": _torso_params(key, obs_dim, hidden),
        "head": emb.init_dense_gaussian_head(jax.random.fold_in(key, 1), hidden, n_actions),
    }
    obs = jax.random.normal(jax.random.fold_in(key, 2), (batch, obs_dim))
    actions = jax.random.normal(jax.random.fold_in(key, 3), (batch, n_actions))
    embedder = emb.Embedder(_features, label=label, method=method, chunk_rows=chunk_rows)
    dim = embedder.dim(params, (obs_dim,))
    kwargs: dict[str, Any] = {}
    if label == "demo":
        kwargs["actions"] = actions
    if label == "sampled":
        kwargs["key"] = jax.random.key(4)
    record: dict[str, Any] = {
        "batch": batch,
        "hidden": hidden,
        "actions": n_actions,
        "dim": dim,
        "method": method,
        "label": label,
        "output_mb": batch * dim * 4 / 1e6,
    }
    start = time.perf_counter()
    jax.block_until_ready(embedder(params, obs, **kwargs))
    record["compile_s"] = time.perf_counter() - start
    seconds = _median_time(lambda: jax.block_until_ready(embedder(params, obs, **kwargs)), repeats)
    record["device_s"] = seconds
    record["device_rows_per_s"] = batch / seconds
    record["device_output_gb_per_s"] = batch * dim * 4 / seconds / 1e9
    if to_host:
        out = np.empty((batch, dim), np.float32)
        out.fill(0.0)  # touch the pages once, as a long-lived loan would be
        embedder.write(params, obs, out, **kwargs)  # compile the chunk shape
        seconds = _median_time(lambda: embedder.write(params, obs, out, **kwargs), repeats)
        record["to_host_chunk_rows"] = chunk_rows
        record["to_host_s"] = seconds
        record["to_host_rows_per_s"] = batch / seconds
        record["to_host_gb_per_s"] = batch * dim * 4 / seconds / 1e9
    return record


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    """Run the grid and print JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", default="1024,4096,16384,65536", help="rows per batch")
    p.add_argument("--hidden", default="256,1024,4096", help="last-layer input widths H")
    p.add_argument("--actions", type=int, default=7, help="action dimension A")
    p.add_argument("--obs-dim", type=int, default=64, help="observation size")
    p.add_argument("--methods", default="closed_form,vmap_grad", help="embedding methods")
    p.add_argument("--labels", default="expected,sampled", help="embedding labels")
    p.add_argument("--chunk-rows", type=int, default=4096, help="rows per host transfer")
    p.add_argument("--repeats", type=int, default=5, help="timed repetitions (median)")
    p.add_argument(
        "--max-output-mb", type=float, default=4096.0, help="skip larger outputs per batch"
    )
    p.add_argument("--no-host", action="store_true", help="device timings only")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    args = p.parse_args(argv)
    results = []
    for hidden in _ints(args.hidden):
        for batch in _ints(args.batch_sizes):
            dim = (hidden + 1) * args.actions + args.actions
            if batch * dim * 4 / 1e6 > args.max_output_mb:
                continue
            for method in args.methods.split(","):
                for label in args.labels.split(","):
                    record = bench_one(
                        batch=batch,
                        hidden=hidden,
                        n_actions=args.actions,
                        obs_dim=args.obs_dim,
                        method=method.strip(),
                        label=label.strip(),
                        chunk_rows=min(args.chunk_rows, batch),
                        repeats=args.repeats,
                        to_host=not args.no_host,
                    )
                    results.append(record)
                    print(
                        f"H={hidden:<5} batch={batch:<6} d={record['dim']:<6} {method:<11} "
                        f"{label:<8} device {record['device_rows_per_s']:>12,.0f} rows/s"
                        + (
                            f"  to host {record['to_host_rows_per_s']:>12,.0f} rows/s"
                            if "to_host_rows_per_s" in record
                            else ""
                        ),
                        file=sys.stderr,
                        flush=True,
                    )
    doc = {
        "benchmark": "amf_selector.jax embeddings",
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "device_kind": jax.devices()[0].device_kind,
        "python": platform.python_version(),
        "results": results,
    }
    text = json.dumps(doc, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
