"""activeft's exact VTL beside the selector's ``vtl`` on activeft's own problem, in one run.

The problem (activeft's documented use): select 10 of 10,000 candidate embeddings (d = 512) for
1,000 prediction targets, with activeft 0.1.1's exact VTL. The two sides compute the same math:

* activeft (``activeft.acquisition_functions.vtl.VTL``, model ``None`` so the rows are the
  embeddings): kernel k(x, x') = x^T x' (``GaussianCovarianceMatrix.from_embeddings`` with
  Sigma = I, no normalisation); with ``noise_std=None`` (its default) the noise variance is
  ``activeft.gaussian.JITTER_ADJUSTMENT`` = 0.01, both when scoring (``get_jitter`` on 1-D
  indices) and when conditioning on a pick (``condition_on`` with a 0-d index); the score of
  candidate j is minus the summed posterior variance of the targets after observing j, and the
  greedy takes ``torch.argmax`` (first maximum), conditions the dense (n+m)^2 covariance on the
  pick and repeats. ``mini_batch_size`` >= n makes the selection exact (one mini batch over all
  candidates; the default 1,000 would select hierarchically from shuffled subsets).
* the selector (``objective="vtl"``): every candidate is a block of one row and its own task
  (T = 10,000), no conditioning rows, ``prior_var=1``, ``normalize=False`` (so its kernel is
  x^T x' too), ``noise_var`` = activeft's 0.01, ``batch_size=10``. Its gain is the weighted
  (1/m) sum of the targets' variance reductions, i.e. activeft's score plus a constant times a
  positive factor: the argmax is the same; ties go to the smaller task id, activeft's to the
  first maximum in its (shuffled) mini batch. After each pick the block's row joins the
  conditioning with the same noise: the same greedy.

The two run in separate processes: activeft in its own virtual environment (it needs torch and
faiss-cpu: ``benches/requirements-activeft.txt``), the selector through the real service
(``amf-selector serve``, the Python client ``amf_selector.Client``, the request loaned in
shared memory and written in place). activeft's time is its ``ActiveDataLoader.next`` call
(its data already in torch tensors); the selector's is client send to ranking received. The
selector's requests alternate its own choice of precision (f32 quadratic forms in the first
step, picks settled in f64: ``docs/design.md``) with ``precision="f64"`` (every form in f64, as
before that path existed), in the same process, so the two are measured side by side.

Not part of CI (activeft takes 11-17 s and ~2.4 GiB per selection here; its environment is
~5.5 GB). Run::

    python3.12 -m venv /work/venv-activeft
    /work/venv-activeft/bin/pip install -r benches/requirements-activeft.txt
    .venv/bin/python benches/activeft_comparison.py --activeft-python /work/venv-activeft/bin/python

Writes benches/results/activeft.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as h  # noqa: E402

# The selector's requests: its own choice of precision, and every product in f64.
PRECISIONS: dict[str, str | None] = {"auto": None, "f64": "f64"}
N_CANDIDATES = 10_000
N_TARGETS = 1_000
DIM = 512
BATCH = 10


def make_problem(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Return activeft's problem: standard normal float32 candidates and targets.

    Parameters
    ----------
    seed : int
        Seed of numpy's default generator.

    Returns
    -------
    tuple of numpy.ndarray
        ``candidates`` (10,000 x 512) and ``targets`` (1,000 x 512), float32.
    """
    rng = np.random.default_rng(seed)
    candidates = rng.standard_normal((N_CANDIDATES, DIM), dtype=np.float32)
    targets = rng.standard_normal((N_TARGETS, DIM), dtype=np.float32)
    return candidates, targets


def activeft_child(npz: Path, repeats: int, out: Path) -> None:
    """Run activeft's exact VTL ``repeats`` times (in activeft's environment) and write JSON.

    Parameters
    ----------
    npz : Path
        File with ``candidates`` and ``targets``.
    repeats : int
        Number of selections, each timed.
    out : Path
        Where the JSON result goes.
    """
    import activeft
    import activeft.gaussian
    import torch
    from activeft import ActiveDataLoader
    from activeft.acquisition_functions.vtl import VTL

    data = np.load(npz)
    candidates = torch.from_numpy(data["candidates"])
    targets = torch.from_numpy(data["targets"])
    n = candidates.shape[0]
    seconds: list[float] = []
    picks: list[list[int]] = []
    values: list[list[float]] = []
    for i in range(repeats):
        torch.manual_seed(i)
        acquisition = VTL(target=targets, noise_std=None, mini_batch_size=n)
        loader = ActiveDataLoader(
            dataset=candidates, batch_size=BATCH, acquisition_function=acquisition
        )
        started = time.perf_counter()
        indices, vals = loader.next(model=None)
        seconds.append(time.perf_counter() - started)
        picks.append([int(x) for x in indices])
        values.append([float(x) for x in vals])
        print(f"  activeft: {seconds[-1]:.2f} s (load {h.load_average()})", file=sys.stderr)
    result = {
        "activeft": activeft.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "noise_var": activeft.gaussian.JITTER_ADJUSTMENT,
        "seconds": seconds,
        "picks": picks,
        "values": values,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }
    out.write_text(json.dumps(result))


def run_activeft(python: str, npz: Path, repeats: int) -> dict[str, Any]:
    """Run :func:`activeft_child` in activeft's interpreter and return its JSON.

    Parameters
    ----------
    python : str
        Interpreter of the virtual environment with activeft, torch and faiss-cpu.
    npz : Path
        The problem.
    repeats : int
        Number of timed selections.

    Returns
    -------
    dict
        The child's result.
    """
    out = npz.with_suffix(".activeft.json")
    subprocess.run(
        [python, __file__, "--child", str(npz), "--repeats", str(repeats), "--out", str(out)],
        check=True,
    )
    result: dict[str, Any] = json.loads(out.read_text())
    return result


def run_selector(
    binary: Path, candidates: np.ndarray, targets: np.ndarray, noise_var: float, repeats: int
) -> dict[str, Any]:
    """Select with the selector's ``vtl`` on one-row blocks through the real service.

    Parameters
    ----------
    binary : Path
        The ``amf-selector`` binary.
    candidates, targets : numpy.ndarray
        The problem.
    noise_var : float
        activeft's noise variance.
    repeats : int
        Number of timed requests of each precision (after one untimed warm-up of each).

    Returns
    -------
    dict
        Per precision (``"auto"``: the selector's choice, ``"f64"``): wall times (client send
        to ranking received), the selector's own timings, picks.
    """
    import amf_selector

    n = candidates.shape[0]
    runs: dict[str, dict[str, list[Any]]] = {
        name: {"seconds": [], "timings": [], "picks": []} for name in PRECISIONS
    }
    with h.Selector(binary, f"bench-activeft-{os.getpid()}") as selector:
        with amf_selector.Client(
            selector.instance, timeout=600.0, max_request_bytes=64 << 20
        ) as client:
            for i, name in itertools.product(range(repeats + 1), PRECISIONS):
                with client.loan(
                    n_targets=targets.shape[0],
                    n_candidates=n,
                    dim=candidates.shape[1],
                    n_blocks=n,
                    n_tasks=n,
                ) as req:
                    np.copyto(req.targets, targets)
                    np.copyto(req.candidates, candidates)
                    req.candidate_block[:] = np.arange(n, dtype=np.uint32)
                    req.block_task[:] = np.arange(n, dtype=np.uint32)
                    started = time.perf_counter()
                    ranking = req.send(
                        objective="vtl",
                        noise_var=noise_var,
                        prior_var=1.0,
                        normalize=False,
                        batch_size=BATCH,
                        precision=PRECISIONS[name],
                    )
                    t = time.perf_counter() - started
                if i == 0:
                    continue  # warm-up: first-touch page faults of the fresh segments
                runs[name]["seconds"].append(t)
                runs[name]["timings"].append(dict(ranking.timings))
                runs[name]["picks"].append([int(x) for x in ranking.picks])
                print(
                    f"  selector ({name}): {t * 1e3:.1f} ms (load {h.load_average()})",
                    file=sys.stderr,
                )
    return runs


def main() -> None:
    """Run both sides, compare the picks, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--activeft-python", default="/work/venv-activeft/bin/python")
    ap.add_argument("--binary", type=Path, default=h.DEFAULT_BINARY)
    ap.add_argument("--repeats", type=int, default=3, help="activeft selections (each ~16 s)")
    ap.add_argument("--selector-repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=h.ROOT / "benches/results/activeft.json")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        activeft_child(args.child, args.repeats, args.out)
        return

    load_start = h.load_average()
    candidates, targets = make_problem(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "problem.npz"
        np.savez(npz, candidates=candidates, targets=targets)
        print("activeft (exact VTL) ...", file=sys.stderr)
        aft = run_activeft(args.activeft_python, npz, args.repeats)
    print("selector (vtl, one-row blocks, through the service) ...", file=sys.stderr)
    ours = run_selector(
        args.binary, candidates, targets, float(aft["noise_var"]), args.selector_repeats
    )

    aft_picks = aft["picks"][0]
    identical = all(p == aft_picks for p in aft["picks"]) and all(
        p == aft_picks for side in ours.values() for p in side["picks"]
    )
    aft_median = statistics.median(aft["seconds"])
    medians = {name: statistics.median(side["seconds"]) for name, side in ours.items()}
    compute = {
        name: statistics.median(t.get("compute", float("nan")) for t in side["timings"])
        for name, side in ours.items()
    }
    ours_median = medians["auto"]
    ratio = aft_median / ours_median
    doc = {
        "benchmark": "activeft",
        "command": "python benches/activeft_comparison.py " + " ".join(sys.argv[1:]),
        "problem": {
            "candidates": N_CANDIDATES,
            "targets": N_TARGETS,
            "dim": DIM,
            "batch": BATCH,
            "data": f"i.i.d. standard normal float32, numpy default_rng({args.seed})",
            "kernel": "x^T x' (prior_var=1, normalize=False)",
            "noise_var": aft["noise_var"],
        },
        "machine": h.machine(),
        "load_average_start": load_start,
        "load_average_end": h.load_average(),
        "activeft": aft,
        "selector": ours["auto"],
        "selector_f64": ours["f64"],
        "activeft_median_seconds": aft_median,
        "selector_median_seconds": ours_median,
        "selector_compute_median_seconds": compute["auto"],
        "selector_f64_median_seconds": medians["f64"],
        "selector_f64_compute_median_seconds": compute["f64"],
        "ratio_activeft_over_selector": ratio,
        "ratio_activeft_over_selector_f64": aft_median / medians["f64"],
        "identical_picks": identical,
        "picks": aft_picks,
        "selector_picks": ours["auto"]["picks"][0],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")

    print(f"\n### activeft exact VTL vs selector `vtl` (load {load_start} -> {h.load_average()})\n")
    print("| | median (s) | runs (s) | peak memory |")
    print("|---|---:|---|---:|")
    print(
        f"| activeft {aft['activeft']} (torch {aft['torch']}, {aft['torch_threads']} threads) "
        f"| {aft_median:.3f} | {', '.join(f'{s:.2f}' for s in aft['seconds'])} "
        f"| {aft['peak_rss_bytes'] / 2**30:.2f} GiB RSS |"
    )
    for name, label in (("auto", "its choice (f32 forms)"), ("f64", '`precision="f64"`')):
        print(
            f"| selector `vtl`, {label}, client send to ranking received "
            f"(engine {compute[name] * 1e3:.1f} ms) | {medians[name]:.4f} | "
            f"{', '.join(f'{s:.4f}' for s in ours[name]['seconds'])} | |"
        )
    print(
        f"\nratio activeft / selector: **{ratio:.0f}x** (f64 forms: "
        f"{aft_median / medians['f64']:.0f}x); identical picks (all 10, in order): **{identical}**"
    )
    print(f"activeft picks: {aft_picks}\nselector picks: {ours['auto']['picks'][0]}")
    if not identical:
        sys.exit(1)


if __name__ == "__main__":
    main()
