"""Bandwidth into a loan from the GPU: plain copy, registered loan, pinned memory; torch and JAX.

Everything side by side in one run on one card, into one real loan of a real selector (the JSON
records the card, its PCIe link, the CPU and the load). Chunks of ``--chunk-mib`` are copied into
the rows of:

torch (chunks of a device tensor, no compute):

* ``plain``: the loan's view by ``HostCopy`` (one blocking ``copy_`` per chunk; pageable memory);
* ``registered``: the same view by ``PinnedCopy`` (segment registered once, async, double-buffered);
* ``pinned``: torch pinned memory (``torch.empty(..., pin_memory=True)``) by the same
  ``PinnedCopy`` loop: the reference of the target;
* ``pinned_whole``: one ``copy_`` of the whole tensor into pinned memory (the link's best).

JAX (chunks of jax arrays, computed beforehand):

* ``plain``: ``np.asarray`` + ``np.copyto`` per chunk (``write_embeddings`` before registration);
* ``registered_cupy`` / ``registered_torch``: ``PinnedCopy`` through DLPack to CuPy / torch;
* ``pinned_cupy`` / ``pinned_torch``: CuPy / torch pinned memory by the same loop.

End to end (compute and copy of an MLP policy's 8,192-wide embeddings, ``--e2e-chunk-rows`` per
chunk): ``Embedder.write`` (torch) and ``write_embeddings`` (JAX), plain vs registered, and the
computation alone. Every registered result is compared with the plain path's bytes.

Median of ``--repeats`` runs after one warm-up. Target: ``registered`` >= 80% of ``pinned``.
Needs torch with CUDA, the selector binary (``AMF_SELECTOR_BIN``) and iceoryx2; JAX and CuPy
are optional (their rows are skipped). On the device machine::

    AMF_SELECTOR_BIN=... AMF_WHEELS=... bash benches/gpu_copy.sh   # bench + GPU tests
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # share the card with torch

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as h  # noqa: E402
import amf_selector  # noqa: E402
from amf_selector.gpu import PinnedCopy, binding_for, pinned_segments  # noqa: E402
from amf_selector.torch import Embedder, HostCopy, write_chunks  # noqa: E402

MIB = 1 << 20


class AlreadyPinned:
    """A registry for memory that is page-locked already (torch / CuPy pinned buffers)."""

    def pin(self, view: np.ndarray, registrar: Any) -> tuple[int, ...]:
        """Nothing to register: no split points."""
        return ()

    def splits(self, view: np.ndarray) -> tuple[int, ...]:
        """No registered cells: a plain copy needs no cut."""
        return ()


def _median(fn: Callable[[], Any], repeats: int) -> tuple[float, list[float]]:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


def _record(name: str, nbytes: int, repeats: int, fn: Callable[[], Any]) -> dict[str, Any]:
    seconds, times = _median(fn, repeats)
    gbps = nbytes / seconds / 1e9
    print(f"  {name:<18} {gbps:8.2f} GB/s  ({seconds * 1e3:8.2f} ms)", file=sys.stderr, flush=True)
    return {"seconds": seconds, "gb_per_s": gbps, "times": times}


def _loop(copy: Any, chunks: Callable[[int, int], Any], n: int, chunk_rows: int) -> None:
    write_chunks(chunks, n, chunk_rows, copy)


def _card() -> dict[str, Any]:
    info: dict[str, Any] = {
        "name": torch.cuda.get_device_name(0),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
    }
    query = "name,driver_version,pcie.link.gen.current,pcie.link.width.current,pcie.link.gen.max"
    try:
        text = subprocess.run(
            ["nvidia-smi", f"--query-gpu={query},pcie.link.width.max", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=20,
        ).stdout.strip()
        info["nvidia_smi"] = text
    except (OSError, subprocess.SubprocessError) as err:
        info["nvidia_smi"] = f"unavailable: {err}"
    return info


def _torch_chunk_size(
    view: np.ndarray,
    pinned: np.ndarray,
    src: torch.Tensor,
    want: np.ndarray,
    rows: int,
    repeats: int,
) -> dict[str, Any]:
    n, d = view.shape
    nbytes = view.nbytes
    print(f" torch: chunks of {rows} rows ({rows * d * 4 / MIB:.0f} MiB)", file=sys.stderr)

    def chunks(a: int, b: int) -> torch.Tensor:
        return src[a:b]

    res: dict[str, Any] = {"chunk_rows": rows, "chunk_mib": rows * d * 4 / MIB}
    pinned_segments().release()  # plain: into pageable memory (the registered run re-registers)
    res["plain"] = _record("plain", nbytes, repeats, lambda: _loop(HostCopy(view), chunks, n, rows))
    view.fill(np.nan)
    probe = PinnedCopy(view)
    _loop(probe, chunks, n, rows)
    assert probe.mode == "pinned", probe.fallback_reason
    res["registered_bytes_equal"] = bool(np.array_equal(view, want))
    res["registered"] = _record(
        "registered", nbytes, repeats, lambda: _loop(PinnedCopy(view), chunks, n, rows)
    )
    res["pinned"] = _record(
        "pinned",
        nbytes,
        repeats,
        lambda: _loop(PinnedCopy(pinned, segments=AlreadyPinned()), chunks, n, rows),
    )
    res["registered_over_pinned"] = res["registered"]["gb_per_s"] / res["pinned"]["gb_per_s"]
    res["registered_over_plain"] = res["registered"]["gb_per_s"] / res["plain"]["gb_per_s"]
    return res


def bench_torch(view: np.ndarray, chunk_mib: list[int], repeats: int) -> dict[str, Any]:
    """Chunked copies of a device tensor into the loan, plain / registered / pinned."""
    n, d = view.shape
    nbytes = view.nbytes
    src = torch.randn(n, d, device="cuda")
    want = src.cpu().numpy()
    pinned = torch.empty((n, d), dtype=torch.float32, pin_memory=True)
    pinned.numpy().fill(0.0)
    out: dict[str, Any] = {"rows": n, "dim": d, "bytes": nbytes, "by_chunk": []}
    registrar = binding_for(src).registrar
    start = time.perf_counter()
    pinned_segments().pin(view, registrar)
    out["register_s"] = time.perf_counter() - start
    out["registered_bytes"] = pinned_segments().pinned_bytes
    print(
        f"torch: {nbytes / 1e9:.2f} GB; registered {out['registered_bytes'] / MIB:.0f} MiB of "
        f"the segment in {out['register_s'] * 1e3:.1f} ms",
        file=sys.stderr,
    )
    for mib in chunk_mib:
        rows = max(1, mib * MIB // (d * 4))
        out["by_chunk"].append(_torch_chunk_size(view, pinned.numpy(), src, want, rows, repeats))
    out["pinned_whole"] = _record(
        "pinned_whole", nbytes, repeats, lambda: pinned.copy_(src, non_blocking=True)
    )
    return out


def _jax_chunk_size(
    view: np.ndarray,
    pinned: dict[str, np.ndarray],
    rows: int,
    seed: int,
    repeats: int,
) -> dict[str, Any]:
    import jax

    n, d = view.shape
    nbytes = view.nbytes
    key = jax.random.key(seed)
    parts = [
        jax.random.normal(jax.random.fold_in(key, i), (min(rows, n - a), d), np.float32)
        for i, a in enumerate(range(0, n, rows))
    ]
    jax.block_until_ready(parts)
    want = np.concatenate([np.asarray(p) for p in parts])
    print(f" jax: chunks of {rows} rows ({rows * d * 4 / MIB:.0f} MiB)", file=sys.stderr)

    def chunks(a: int, b: int) -> Any:
        return parts[a // rows]

    def plain() -> None:
        for i, a in enumerate(range(0, n, rows)):
            np.copyto(view[a : a + rows], np.asarray(parts[i]))

    res: dict[str, Any] = {"chunk_rows": rows, "chunk_mib": rows * d * 4 / MIB}
    res["plain"] = _record("plain", nbytes, repeats, plain)
    for name, target in pinned.items():
        view.fill(np.nan)
        probe = PinnedCopy(view, binding=name)
        _loop(probe, chunks, n, rows)
        assert probe.mode == "pinned", probe.fallback_reason
        res[f"registered_{name}_bytes_equal"] = bool(np.array_equal(view, want))
        res[f"registered_{name}"] = _record(
            f"registered_{name}",
            nbytes,
            repeats,
            lambda name=name: _loop(PinnedCopy(view, binding=name), chunks, n, rows),
        )
        res[f"pinned_{name}"] = _record(
            f"pinned_{name}",
            nbytes,
            repeats,
            lambda name=name, target=target: _loop(
                PinnedCopy(target, segments=AlreadyPinned(), binding=name), chunks, n, rows
            ),
        )
        res[f"registered_{name}_over_pinned"] = (
            res[f"registered_{name}"]["gb_per_s"] / res[f"pinned_{name}"]["gb_per_s"]
        )
    return res


def bench_jax(view: np.ndarray, chunk_mib: list[int], repeats: int) -> dict[str, Any]:
    """Chunked copies of jax arrays into the loan: plain / registered (CuPy, torch) / pinned."""
    try:
        import jax
    except ImportError:
        return {"skipped": "jax is not installed"}
    if jax.default_backend() != "gpu":
        return {"skipped": f"jax backend is {jax.default_backend()}, not gpu"}
    try:
        import cupy
    except ImportError:
        cupy = None
    n, d = view.shape
    out: dict[str, Any] = {"jax": jax.__version__, "cupy": getattr(cupy, "__version__", None)}
    pinned: dict[str, np.ndarray] = {}
    if cupy is not None:
        memory = cupy.cuda.alloc_pinned_memory(view.nbytes)
        pinned["cupy"] = np.frombuffer(memory, np.float32, n * d).reshape(n, d)
    pinned["torch"] = torch.empty((n, d), dtype=torch.float32, pin_memory=True).numpy()
    for target in pinned.values():
        target.fill(0.0)
    out["by_chunk"] = [
        _jax_chunk_size(view, pinned, max(1, mib * MIB // (d * 4)), mib, repeats)
        for mib in chunk_mib
    ]
    return out


def bench_e2e_torch(view: np.ndarray, chunk_rows: int, repeats: int) -> dict[str, Any]:
    """Embedder.write of an MLP policy (d = 8,192) into the loan: plain vs registered."""
    n, d = view.shape
    hidden = d // 8 - 1  # head nn.Linear(hidden, 8): d = 8 * (hidden + 1)
    policy = torch.nn.Sequential(
        torch.nn.Linear(64, 1024),
        torch.nn.Tanh(),
        torch.nn.Linear(1024, hidden),
        torch.nn.Tanh(),
        torch.nn.Linear(hidden, 8),
    )
    embedder = Embedder(policy.cuda().eval(), "4", chunk_rows=chunk_rows)
    assert embedder.dim() == d
    obs = torch.randn(n, 64, device="cuda")
    nbytes = view.nbytes
    print(f"torch end to end: {n} rows x {d}, chunks of {chunk_rows} rows", file=sys.stderr)
    res: dict[str, Any] = {"rows": n, "dim": d, "chunk_rows": chunk_rows}
    res["compute"] = _record("compute only", nbytes, repeats, lambda: embedder(obs))
    want = embedder(obs).cpu().numpy()
    pinned_segments().release()  # plain: into pageable memory
    res["plain"] = _record(
        "write plain", nbytes, repeats, lambda: embedder.write(obs, out=view, copy=HostCopy(view))
    )
    view.fill(np.nan)
    embedder.write(obs, out=view)
    res["registered_bytes_equal"] = bool(np.array_equal(view, want))
    res["registered"] = _record(
        "write registered", nbytes, repeats, lambda: embedder.write(obs, out=view)
    )
    res["registered_over_plain"] = res["registered"]["gb_per_s"] / res["plain"]["gb_per_s"]
    return res


def bench_e2e_jax(view: np.ndarray, chunk_rows: int, repeats: int) -> dict[str, Any]:
    """write_embeddings of an MLP policy (d = 8,192) into the loan: plain vs registered."""
    try:
        import jax
        import jax.numpy as jnp
    except ImportError:
        return {"skipped": "jax is not installed"}
    if jax.default_backend() != "gpu":
        return {"skipped": f"jax backend is {jax.default_backend()}, not gpu"}
    from amf_selector.jax import Embedder as JaxEmbedder
    from amf_selector.jax.embeddings import init_dense_gaussian_head

    n, d = view.shape
    actions = 4
    hidden = (d - 2 * actions) // actions  # mean kernel H*A + mean bias A + log-std bias A
    key = jax.random.key(0)
    params = {
        "w1": jax.random.normal(key, (64, 1024)) / 8,
        "w2": jax.random.normal(jax.random.fold_in(key, 1), (1024, hidden)) / 32,
        "head": init_dense_gaussian_head(jax.random.fold_in(key, 2), hidden, actions),
    }

    def features(p: Any, obs: Any) -> Any:
        return jnp.tanh(jnp.tanh(obs @ p["w1"]) @ p["w2"])

    embedder = JaxEmbedder(features, chunk_rows=chunk_rows)
    assert embedder.dim(params, (64,)) == d
    obs = jax.random.normal(jax.random.fold_in(key, 3), (n, 64))
    nbytes = view.nbytes
    print(f"jax end to end: {n} rows x {d}, chunks of {chunk_rows} rows", file=sys.stderr)
    res: dict[str, Any] = {"rows": n, "dim": d, "chunk_rows": chunk_rows}
    res["compute"] = _record(
        "compute only", nbytes, repeats, lambda: embedder(params, obs).block_until_ready()
    )
    want = np.asarray(embedder(params, obs))
    pinned_segments().release()  # plain: into pageable memory
    res["plain"] = _record(
        "write plain", nbytes, repeats, lambda: embedder.write(params, obs, view, pinned=False)
    )
    view.fill(np.nan)
    embedder.write(params, obs, view)
    res["registered_bytes_equal"] = bool(np.array_equal(view, want))
    res["registered"] = _record(
        "write registered", nbytes, repeats, lambda: embedder.write(params, obs, view)
    )
    res["registered_over_plain"] = res["registered"]["gb_per_s"] / res["plain"]["gb_per_s"]
    return res


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _summary(doc: dict[str, Any]) -> str:
    lines = [f"card: {doc['card']['name']} ({doc['card'].get('nvidia_smi', '')})"]
    t = doc["torch"]
    for r in t["by_chunk"]:
        lines.append(
            f"torch {r['chunk_mib']:5.0f} MiB chunks: plain {r['plain']['gb_per_s']:6.2f}  "
            f"registered {r['registered']['gb_per_s']:6.2f}  pinned {r['pinned']['gb_per_s']:6.2f}"
            f" GB/s  registered/pinned {r['registered_over_pinned']:.2f}"
        )
    lines.append(f"torch pinned_whole {t['pinned_whole']['gb_per_s']:.2f} GB/s")
    j = doc["jax"]
    for r in j.get("by_chunk", []):
        parts = [f"plain {r['plain']['gb_per_s']:6.2f}"]
        for name in ("cupy", "torch"):
            if f"registered_{name}" in r:
                parts.append(
                    f"{name} {r[f'registered_{name}']['gb_per_s']:6.2f} / pinned "
                    f"{r[f'pinned_{name}']['gb_per_s']:6.2f}"
                )
        lines.append(f"jax {r['chunk_mib']:5.0f} MiB chunks: " + "  ".join(parts) + " GB/s")
    for name in ("e2e_torch", "e2e_jax"):
        r = doc[name]
        if "skipped" in r:
            lines.append(f"{name}: skipped ({r['skipped']})")
            continue
        lines.append(
            f"{name}: compute {r['compute']['gb_per_s']:6.2f}  plain {r['plain']['gb_per_s']:6.2f}"
            f"  registered {r['registered']['gb_per_s']:6.2f} GB/s of embeddings "
            f"(bytes equal: {r['registered_bytes_equal']})"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run everything and print the JSON (and a short table on stderr)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gib", type=float, default=1.0, help="bytes copied per run, in GiB")
    p.add_argument("--dim", type=int, default=8192, help="row width d (floats)")
    p.add_argument("--chunk-mib", default="4,16,64", help="chunk sizes of the copy rows (MiB)")
    p.add_argument("--e2e-chunk-rows", type=int, default=4096, help="rows per computed chunk")
    p.add_argument("--repeats", type=int, default=7, help="timed runs (median)")
    p.add_argument("--binary", type=Path, default=None, help="amf-selector binary")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("needs a CUDA device (torch.cuda.is_available() is False)", file=sys.stderr)
        return 2
    st = os.statvfs("/dev/shm")
    free = st.f_bavail * st.f_frsize
    nbytes = min(int(args.gib * (1 << 30)), free // 3)
    rows = nbytes // (args.dim * 4)
    doc: dict[str, Any] = {
        "benchmark": "GPU -> loan bandwidth (amf_selector.gpu)",
        "card": _card(),
        "machine": h.machine(),
        "load_before": h.load_average(),
        "dev_shm_free_bytes": free,
        "repeats": args.repeats,
    }
    binary = args.binary or amf_selector.default_selector_binary()
    with amf_selector.selector_process(binary) as instance:
        with amf_selector.Client(instance, max_request_bytes=rows * args.dim * 4 + MIB) as client:
            with client.loan(
                n_targets=rows, n_candidates=1, dim=args.dim, n_blocks=1, n_tasks=1
            ) as req:
                view = req.targets
                view.fill(0.0)  # touch every page once, as a long-lived loan's are
                chunk_mib = _ints(args.chunk_mib)
                doc["torch"] = bench_torch(view, chunk_mib, args.repeats)
                doc["jax"] = bench_jax(view, chunk_mib, args.repeats)
                doc["e2e_torch"] = bench_e2e_torch(view, args.e2e_chunk_rows, args.repeats)
                doc["e2e_jax"] = bench_e2e_jax(view, args.e2e_chunk_rows, args.repeats)
                doc["pinned_segments"] = {
                    "registered_cells": pinned_segments().registered,
                    "pinned_bytes": pinned_segments().pinned_bytes,
                    "cell_bytes": pinned_segments().cell_bytes,
                }
    doc["load_after"] = h.load_average()
    text = json.dumps(doc, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    print(_summary(doc), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
