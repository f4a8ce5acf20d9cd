"""W1 ranking: the best straightforward numpy implementation beside the selector, in one run.

What a user would write instead of the selector: the same exact math
(docs/design.md#semantics-of-rank) in weight space, whitened, with numpy only (no scipy):

* P = I + s^2 Phi_D^T Phi_D / rho^2 (float64 GEMM), L = ``np.linalg.cholesky(P)`` and an explicit
  L^-1 (``np.linalg.inv``; no ``solve_triangular`` without scipy), refactored after every pick;
* per greedy step: whitened candidates Z = L^-1 Psi_C (float64), per-block Grams
  M_b = Z_b^T Z_b + rho^2 I, batched ``np.linalg.cholesky``, and Y_b = L_b^-1 Z_b^T folded into
  the candidates (so no per-target block solve);
* targets streamed in chunks: whitened z = L^-1 psi by a float32 GEMM, then the float32 cross
  products Y z (the selector's f32 GEMMs), squared and summed per block, ``np.log1p`` gains
  accumulated in float64; v_a = ||z_a||^2.

The selector runs through its offline CLI on the same npz (``amf-selector rank --input w1.npz
--output -``): its wall time includes process start and reading the 110 MB file; its
``compute_us`` is the engine alone. Scores and picks of the two are compared.

Run (OpenBLAS kernel selection as shipped: the test setup's OPENBLAS_CORETYPE and
OPENBLAS_L2_SIZE are removed for this command only)::

    env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE .venv/bin/python benches/numpy_baseline.py

Writes benches/results/numpy_baseline.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SHAPES = {
    "w1": dict(
        tasks=10, targets=20_000, blocks=100, block_rows=50, dim=1024, conditioning=2000, batch=4
    ),
    "small": dict(
        tasks=4, targets=2000, blocks=16, block_rows=25, dim=128, conditioning=200, batch=3
    ),
}
NOISE_VAR = 0.1
PRIOR_VAR = 1.0


def make_request(shape: dict[str, int], seed: int = 1) -> dict[str, Any]:
    """Synthetic request: i.i.d. uniform(-0.5, 0.5) float32 embeddings."""
    rng = np.random.default_rng(seed)
    d = shape["dim"]
    r = shape["blocks"] * shape["block_rows"]

    def rows(n: int) -> np.ndarray:
        return (rng.random((n, d), dtype=np.float32) - np.float32(0.5)).astype(np.float32)

    return dict(
        targets=rows(shape["targets"]),
        conditioning=rows(shape["conditioning"]),
        candidates=rows(r),
        candidate_block=(np.arange(r) // shape["block_rows"]).astype(np.uint32),
        block_task=(np.arange(shape["blocks"]) % shape["tasks"]).astype(np.uint32),
        target_tasks=(np.arange(shape["targets"]) % shape["tasks"]).astype(np.uint32),
    )


def rank_numpy(req: dict[str, Any], n_tasks: int, batch: int, chunk: int = 2048) -> dict[str, Any]:
    """Greedy AMF ranking, whitened weight space, numpy only. Returns scores, picks, phases."""
    t_all = time.perf_counter()
    phases: dict[str, float] = {}

    def tick(name: str, t0: float) -> float:
        t1 = time.perf_counter()
        phases[name] = phases.get(name, 0.0) + t1 - t0
        return t1

    t0 = time.perf_counter()
    phi_t = req["targets"]
    phi_c = req["candidates"]
    phi_d = req["conditioning"]
    n, d = phi_t.shape
    block_of = req["candidate_block"].astype(np.int64)
    n_blocks = int(block_of.max()) + 1
    starts = np.searchsorted(block_of, np.arange(n_blocks))
    ends = np.append(starts[1:], len(block_of))
    sizes = ends - starts
    equal = bool(np.all(sizes == sizes[0]))
    block_task = req["block_task"].astype(np.int64)
    omega = np.full(n, 1.0 / n)
    kappa = float(np.einsum("ij,ij->", phi_t, phi_t, dtype=np.float64)) / n
    s = np.sqrt(PRIOR_VAR / kappa)
    rho2 = NOISE_VAR
    t0 = tick("setup", t0)

    precision = np.eye(d) + (s * s / rho2) * (phi_d.T.astype(np.float64) @ phi_d.astype(np.float64))
    t0 = tick("conditioning", t0)

    picks: list[int] = []
    first_scores = None
    for step in range(max(batch, 1)):
        t0 = time.perf_counter()
        chol = np.linalg.cholesky(precision)
        linv = np.linalg.inv(chol)
        linv32 = linv.astype(np.float32)
        t0 = tick("factorisation", t0)
        # Whitened candidates, block Grams and their factors, Y_b = L_b^-1 Z_b^T.
        z_c = linv @ (s * phi_c.T.astype(np.float64))  # d x R
        y = np.empty((phi_c.shape[0], d), dtype=np.float32)
        if equal:
            m = int(sizes[0])
            zb = z_c.T.reshape(n_blocks, m, d)  # K x m x d
            gram = zb @ zb.transpose(0, 2, 1) + rho2 * np.eye(m)
            lb = np.linalg.cholesky(gram)
            y[:] = np.linalg.solve(lb, zb).reshape(-1, d)
        else:
            for b in range(n_blocks):
                zb = z_c[:, starts[b] : ends[b]].T
                lb = np.linalg.cholesky(zb @ zb.T + rho2 * np.eye(len(zb)))
                y[starts[b] : ends[b]] = np.linalg.solve(lb, zb)
        t0 = tick("candidate transform", t0)
        gains = np.zeros(n_blocks)
        for a0 in range(0, n, chunk):
            a1 = min(n, a0 + chunk)
            z = (phi_t[a0:a1] @ linv32.T) * np.float32(s)  # chunk x d, float32 GEMM
            v = np.einsum("ij,ij->i", z, z, dtype=np.float64)
            t0 = tick("target whitening", t0)
            cross = z @ y.T  # chunk x R, float32 GEMM
            t0 = tick("cross GEMM", t0)
            sq = cross * cross
            if equal:
                red = sq.reshape(a1 - a0, n_blocks, -1).sum(axis=2, dtype=np.float64)
            else:
                red = np.add.reduceat(sq, starts, axis=1, dtype=np.float64)
            red = np.minimum(red, v[:, None])
            g = 0.5 * np.log1p(red / (v[:, None] - red + rho2))
            gains += omega[a0:a1] @ g
            t0 = tick("gain reduction", t0)
        scores = {}
        for task in range(n_tasks):
            mine = np.flatnonzero(block_task == task)
            if len(mine):
                scores[task] = float(gains[mine].mean())
        best = max(scores, key=lambda t: (scores[t], -t))
        if step == 0:
            first_scores = scores
        if step == batch:
            break
        picks.append(best)
        if step + 1 < batch:
            b = int(np.flatnonzero(block_task == best)[0])
            rows = s * phi_c[starts[b] : ends[b]].astype(np.float64)
            precision += rows.T @ rows / rho2
            tick("greedy update", t0)
    return dict(
        scores=first_scores,
        picks=picks,
        seconds=time.perf_counter() - t_all,
        phases=phases,
    )


def blas_info() -> dict[str, Any]:
    """Which BLAS numpy runs and with which kernel (threadpoolctl if installed)."""
    try:
        from threadpoolctl import threadpool_info  # type: ignore[import-not-found]

        return {"source": "threadpoolctl", "pools": threadpool_info()}
    except ImportError:
        pass
    info: dict[str, Any] = {"source": "numpy.show_config"}
    try:
        cfg = np.show_config(mode="dicts")  # type: ignore[call-arg]
        info["build"] = cfg.get("Build Dependencies", {}).get("blas", {})
        info["simd"] = cfg.get("SIMD Extensions", {})
    except TypeError:
        info["build"] = "numpy < 1.26: see np.show_config()"
    try:
        import ctypes

        libs = [
            p for p in Path(np.__file__).parent.parent.glob("numpy.libs/libscipy_openblas*.so*")
        ]
        libs += [p for p in Path(np.__file__).parent.parent.glob("numpy.libs/libopenblas*.so*")]
        if libs:
            lib = ctypes.CDLL(str(libs[0]))
            for fn, key in (
                ("scipy_openblas_get_corename64_", "corename"),
                ("openblas_get_corename", "corename"),
            ):
                if hasattr(lib, fn):
                    getattr(lib, fn).restype = ctypes.c_char_p
                    info[key] = getattr(lib, fn)().decode()
                    break
            for fn in ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads"):
                if hasattr(lib, fn):
                    info["threads"] = getattr(lib, fn)()
                    break
            info["library"] = libs[0].name
    except OSError:
        pass
    return info


def run_selector(npz: Path, binary: Path) -> dict[str, Any]:
    """Rank ``npz`` with the offline CLI; wall time, the engine's own time, and the answer."""
    started = time.perf_counter()
    done = subprocess.run(
        [str(binary), "rank", "--input", str(npz), "--output", "-"],
        check=True,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - started
    out = json.loads(done.stdout)
    return dict(wall_seconds=wall, compute_seconds=out["timings"]["compute_us"] / 1e6, answer=out)


def main() -> None:
    """Run both side by side, compare, write the JSON and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workload", choices=sorted(SHAPES), default="w1")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--binary", type=Path, default=ROOT / "target/release/amf-selector")
    ap.add_argument("--out", type=Path, default=ROOT / "benches/results/numpy_baseline.json")
    args = ap.parse_args()

    for var in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        if var in os.environ:
            print(
                f"warning: {var}={os.environ[var]} is set; OpenBLAS may not use its best kernel",
                file=sys.stderr,
            )
    shape = SHAPES[args.workload]
    req = make_request(shape)
    request_bytes = sum(a.nbytes for a in req.values())
    sys.path.insert(0, str(ROOT / "python"))
    from amf_selector import save_request

    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / f"{args.workload}.npz"
        save_request(
            npz,
            objective="amf",
            batch_size=shape["batch"],
            n_tasks=shape["tasks"],
            noise_var=NOISE_VAR,
            prior_var=PRIOR_VAR,
            **req,
        )
        # Interleave the two so that both see the same machine load.
        for rep in range(args.repeats):
            sel = run_selector(npz, args.binary)
            ref = rank_numpy(req, shape["tasks"], shape["batch"])
            rows.append(dict(repeat=rep, selector=sel, numpy=ref))
            print(
                f"  repeat {rep}: selector {sel['wall_seconds']:.3f} s wall "
                f"({sel['compute_seconds']:.3f} s engine), numpy {ref['seconds']:.3f} s, "
                f"load {os.getloadavg()[0]:.2f}",
                file=sys.stderr,
            )

    best_sel = min(rows, key=lambda r: r["selector"]["wall_seconds"])["selector"]
    best_engine = min(r["selector"]["compute_seconds"] for r in rows)
    best_np = min(rows, key=lambda r: r["numpy"]["seconds"])["numpy"]
    answer = best_sel["answer"]
    sel_scores = {e["task"]: e["score"] for e in answer["ranking"]}
    rel = max(abs(sel_scores[t] - s) / abs(s) for t, s in best_np["scores"].items())
    same_picks = answer["picks"] == best_np["picks"]
    result = dict(
        benchmark="numpy_baseline",
        command=" ".join(
            ["env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE .venv/bin/python"]
            + ["benches/numpy_baseline.py", *sys.argv[1:]]
        ),
        workload=args.workload,
        shape=shape,
        request_bytes=request_bytes,
        machine=dict(cores=os.cpu_count(), platform=platform.platform()),
        python=platform.python_version(),
        numpy=np.__version__,
        blas=blas_info(),
        load_average_end=os.getloadavg(),
        selector_wall_seconds=best_sel["wall_seconds"],
        selector_engine_seconds=best_engine,
        numpy_seconds=best_np["seconds"],
        numpy_phases=best_np["phases"],
        speedup_wall=best_np["seconds"] / best_sel["wall_seconds"],
        speedup_engine=best_np["seconds"] / best_engine,
        max_relative_score_difference=rel,
        same_picks=same_picks,
        selector_picks=answer["picks"],
        numpy_picks=best_np["picks"],
        repeats=[
            dict(
                selector_wall=r["selector"]["wall_seconds"],
                selector_engine=r["selector"]["compute_seconds"],
                numpy=r["numpy"]["seconds"],
            )
            for r in rows
        ],
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str) + "\n")

    blas = result["blas"]
    kernel = blas.get("corename") or next(
        (
            p.get("architecture")
            for p in blas.get("pools", [])
            if p.get("internal_api") == "openblas"
        ),
        "?",
    )
    load = os.getloadavg()[0]
    title = f"numpy vs selector, {args.workload} (best of {args.repeats}, load at end {load:.2f})"
    print(f"\n### {title}\n")
    print(f"numpy {np.__version__}, BLAS kernel: {kernel} ({blas.get('source')})\n")
    print("| | seconds | numpy / this |")
    print("|---|---:|---:|")
    print(f"| numpy (in-process) | {best_np['seconds']:.3f} | 1.00 |")
    wall = best_sel["wall_seconds"]
    speedup = result["speedup_wall"]
    print(f"| selector CLI, wall (process + npz read + engine) | {wall:.3f} | {speedup:.2f} |")
    print(
        f"| selector engine (`compute_us`) | {best_engine:.3f} | {result['speedup_engine']:.2f} |"
    )
    print(
        f"\nSame picks: {same_picks} ({answer['picks']} vs {best_np['picks']}); "
        f"max relative score difference {rel:.1e}.\n"
    )
    print("numpy phases (s): " + ", ".join(f"{k} {v:.3f}" for k, v in best_np["phases"].items()))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
