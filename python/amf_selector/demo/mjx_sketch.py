"""Does embedding more than the last layer help AMF? The MJX loop with sketched embeddings.

The MJX reaching experiment of :mod:`amf_selector.demo.mjx` (same tasks, pre-trained policies,
expert episodes and fine-tuning), with AMF ranking tasks on loss-gradient embeddings of:

* ``last``: the last layer (the paper's AMF-NN, the default of :mod:`~amf_selector.demo.mjx`);
* ``last2``: the last hidden layer and the head (``params=("torso/1", "head")``);
* ``all``: every parameter (an empirical NTK of the loss);

each exact (the MLP is small enough) and CountSketched to each width k of ``--widths``, plus
``uniform`` for scale. Every variant starts from the same pre-trained policy of each seed, so
AUC differences are paired by seed.

Where the exact width is feasible (``last2``, ``all``) every round also ranks the same pool in
the sketched spaces and in the last-layer space: top-1 agreement and Kendall's tau of the task
scores against the exact ranking say how much of the exact ranking a sketch keeps (and how
different the last layer's ranking is, for scale).

Run ``python -m amf_selector.demo.mjx_sketch --out DIR`` (``--seeds``, ``--rounds``,
``--widths``, ``--variants``); it writes ``DIR/results.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np

import amf_selector

from ..jax import Embedder
from ..jax.policy import init_mlp_policy, mlp_features
from ..process import exit_on_sigterm, selector_process
from .mjx import (
    ExperimentConfig,
    RoundView,
    RunResult,
    Timer,
    Worker,
    _jsonable,
    prepare_seed,
    run_strategy,
    summarize,
    throughput,
)

__all__ = ["PARAM_SETS", "Variant", "kendall_tau", "main", "variants"]

#: The parameter sets compared: name -> ``Embedder(params=...)``.
PARAM_SETS: dict[str, str | tuple[str, ...]] = {
    "last": "last",
    "last2": ("torso/1", "head"),
    "all": "all",
}
#: Parameter sets whose exact rows are also ranked in the sketched spaces (agreement).
_PROBED = ("last2", "all")
SKETCH_SEED = 7


@dataclass(frozen=True)
class Variant:
    """One arm of the comparison: a strategy and the embedding it ranks with."""

    name: str
    strategy: str
    params: str | tuple[str, ...]
    sketch: int | None

    @property
    def param_set(self) -> str:
        """The name of the parameter set (``last``, ``last2``, ``all``)."""
        return self.name.split("-k")[0] if self.strategy == "amf" else "last"


def variants(widths: Sequence[int]) -> list[Variant]:
    """Every arm: exact and sketched per parameter set (``last`` exact only), and uniform."""
    arms = [Variant("last", "amf", "last", None)]
    for name in ("last2", "all"):
        arms.append(Variant(name, "amf", PARAM_SETS[name], None))
        arms += [Variant(f"{name}-k{k}", "amf", PARAM_SETS[name], k) for k in widths]
    arms.append(Variant("uniform", "uniform", "last", None))
    return arms


def kendall_tau(a: np.ndarray, b: np.ndarray) -> float:
    """Kendall's tau-b of two score vectors (ties counted as neither concordant nor not)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    i, j = np.triu_indices(len(a), k=1)
    da, db = np.sign(a[i] - a[j]), np.sign(b[i] - b[j])
    n_a, n_b = np.count_nonzero(da), np.count_nonzero(db)
    if n_a == 0 or n_b == 0:
        return math.nan
    return float(np.sum(da * db) / math.sqrt(n_a * n_b))


def _scores(ranking: amf_selector.Ranking, n_tasks: int) -> np.ndarray:
    scores = np.full(n_tasks, -np.inf)
    scores[np.asarray(ranking.tasks, np.int64)] = ranking.scores
    return scores


@dataclass
class Agreement:
    """Rounds of one exact run re-ranked in other spaces."""

    probes: dict[str, Embedder]
    n_tasks: int
    client: amf_selector.Client | None = None
    records: dict[str, list[dict[str, float]]] = field(default_factory=dict)

    def __call__(self, view: RoundView) -> None:
        """Rank ``view``'s pool in every probe space and compare with the exact ranking."""
        assert self.client is not None
        worker = view.worker
        exact = _scores(view.ranking, self.n_tasks)
        saved, worker.timer = worker.timer, Timer()  # keep the run's own timings clean
        try:
            for name, embedder in self.probes.items():
                arrays = worker.pool_arrays(view.policy, view.pool, view.n_demos, None, embedder)
                other = self.client.rank_pool(**arrays, **view.request)
                self.records.setdefault(name, []).append(
                    {
                        "tau": kendall_tau(exact, _scores(other, self.n_tasks)),
                        "top1": float(int(other.tasks[0]) == int(view.ranking.tasks[0])),
                        "picks": float(list(other.picks) == list(view.ranking.picks)),
                    }
                )
        finally:
            worker.timer = saved

    def summary(self) -> dict[str, Any]:
        """Mean top-1 agreement, Kendall's tau (95% band) and equal-pick rate per probe."""
        out = {}
        for name, recs in self.records.items():
            tau = np.array([r["tau"] for r in recs if math.isfinite(r["tau"])])
            half = 1.96 * tau.std(ddof=1) / math.sqrt(len(tau)) if len(tau) > 1 else 0.0
            out[name] = {
                "rounds": len(recs),
                "top1_agreement": float(np.mean([r["top1"] for r in recs])),
                "kendall_tau": float(tau.mean()) if len(tau) else math.nan,
                "kendall_tau_ci": [float(tau.mean() - half), float(tau.mean() + half)]
                if len(tau)
                else [math.nan, math.nan],
                "same_picks": float(np.mean([r["picks"] for r in recs])),
            }
        return out


def _embedder(base: ExperimentConfig, params: str | tuple[str, ...], k: int | None) -> Embedder:
    return Embedder(
        mlp_features,
        head_params=lambda p: p["head"],
        label=base.label,
        chunk_rows=base.chunk_rows,
        params=params,
        sketch=k,
        sketch_seed=SKETCH_SEED,
    )


def _probes(base: ExperimentConfig, variant: Variant, widths: Sequence[int]) -> dict[str, Embedder]:
    probes = {f"{variant.name}-k{k}": _embedder(base, variant.params, k) for k in widths}
    probes["last"] = _embedder(base, "last", None)
    return probes


def run_comparison(
    base: ExperimentConfig,
    arms: Sequence[Variant],
    widths: Sequence[int],
    instance: str,
    progress: Any,
) -> dict[str, Any]:
    """Run every arm on the same seeds; return the results record.

    One worker serves every arm (its rollouts and fine-tuning compile once) and each seed's
    pre-training and expert bank are made once and shared by the arms, which differ only in
    the embedder the worker ranks with: the comparison is paired by seed.
    """
    strategies = tuple(dict.fromkeys(arm.strategy for arm in arms))
    worker = Worker(replace(base, strategies=strategies))
    embedders = {arm.name: _embedder(base, arm.params, arm.sketch) for arm in arms}
    probes = {
        arm.name: Agreement(_probes(base, arm, widths), base.env.n_tasks)
        for arm in arms
        if arm.sketch is None and arm.name in _PROBED
    }
    timers = {arm.name: Timer() for arm in arms}
    seconds = dict.fromkeys(embedders, 0.0)
    results: dict[str, list[RunResult]] = {arm.name: [] for arm in arms}
    t0 = time.perf_counter()
    with amf_selector.Client(instance, timeout=300.0) as client:
        for probe in probes.values():
            probe.client = client
        for seed in range(base.seeds):
            worker.timer = Timer()
            setup = prepare_seed(worker, seed)
            for arm in arms:
                worker.embedder, worker.timer = embedders[arm.name], timers[arm.name]
                start = time.perf_counter()
                result = run_strategy(worker, setup, arm.strategy, client, probes.get(arm.name))
                seconds[arm.name] += time.perf_counter() - start
                results[arm.name].append(result)
                progress(
                    f"[{time.perf_counter() - t0:6.0f} s] seed {seed} {arm.name:<12} "
                    f"success {result.initial:.2f} -> {result.curve[-1]:.2f}  "
                    f"auc {np.mean(result.curve):.3f}  ({result.seconds:.0f} s)"
                )
    theta = _any_theta(worker)
    timings: dict[str, dict[str, Any]] = {}
    spaces: dict[str, Any] = {}
    for arm in arms:
        worker.timer = timers[arm.name]
        tp = throughput(worker, results[arm.name])
        timings[arm.name] = {
            "seconds": seconds[arm.name],
            "embedding_rows_per_s": tp["embedding_rows_per_s"],
            "selector_compute_ms": tp["selector_compute_ms"],
            "selector_round_trip_ms": tp["selector_round_trip_ms"],
            "selector_request_mb": tp["selector_request_mb"],
            "embedding_first_call_s": tp["first_call_seconds"].get("embeddings"),
        }
        spaces[arm.name] = embedders[arm.name].space(theta).to_dict()
    agreement = {name: probe.summary() for name, probe in probes.items()}
    return _record(base, arms, results, timings, agreement, spaces)


def _any_theta(worker: Worker) -> Any:
    """Parameters of the worker's policy shape (the space depends on shapes only)."""
    cfg = worker.config
    return init_mlp_policy(jax.random.key(0), worker.obs_dim, worker.action_dim, cfg.hidden)


def _record(
    base: ExperimentConfig,
    arms: Sequence[Variant],
    results: dict[str, list[RunResult]],
    timings: dict[str, Any],
    agreement: dict[str, Any],
    spaces: dict[str, Any],
) -> dict[str, Any]:
    rows = []
    reference = np.array([np.mean(r.curve) for r in results["last"]]) if "last" in results else None
    for arm in arms:
        (summary,) = summarize(results[arm.name], (arm.strategy,))
        summary = {"variant": arm.name, **summary, "space": spaces[arm.name], **timings[arm.name]}
        aucs = np.array([np.mean(r.curve) for r in results[arm.name]])
        if reference is not None and arm.name != "last":
            diff = aucs - reference
            half = 1.96 * diff.std(ddof=1) / math.sqrt(len(diff)) if len(diff) > 1 else 0.0
            summary["this_minus_last"] = {
                "mean": float(diff.mean()),
                "ci": [float(diff.mean() - half), float(diff.mean() + half)],
                "better_seeds": int(np.sum(diff > 0)),
                "ties": int(np.sum(diff == 0)),
            }
        summary["initial_per_seed"] = [r.initial for r in results[arm.name]]
        rows.append(summary)
    return {
        "variants": rows,
        "agreement": agreement,
        "config": _jsonable(asdict(base)),
        "sketch_seed": SKETCH_SEED,
        "machine": {
            "cpu": _cpu_model(),
            "load_average_end": _load(),
            "python": platform.python_version(),
        },
    }


def format_table(record: dict[str, Any]) -> str:
    """Text table: AUC with its band, the paired difference to ``last``, d, costs."""
    lines = [
        f"{'variant':<12} {'d':>6} {'AUC':>6} {'95% CI':>15} {'this - last (paired 95% CI)':>30} "
        f"{'rows/s':>9} {'sel. ms':>8}"
    ]
    for v in record["variants"]:
        lo, hi = v["auc_ci"]
        paired = v.get("this_minus_last")
        ptxt = ""
        if paired:
            plo, phi = paired["ci"]
            ptxt = f"{paired['mean']:+.3f} [{plo:+.3f}, {phi:+.3f}] "
            ptxt += f"{paired['better_seeds']}/{v['seeds']}"
        lines.append(
            f"{v['variant']:<12} {v['space']['dim']:>6} {v['auc']:>6.3f} [{lo:>6.3f}, {hi:>6.3f}] "
            f"{ptxt:>30} {v['embedding_rows_per_s']:>9,.0f} {v['selector_compute_ms']:>8.1f}"
        )
    for exact, probes in record["agreement"].items():
        for name, a in probes.items():
            lo, hi = a["kendall_tau_ci"]
            lines.append(
                f"agreement with exact {exact:<6} of {name:<10}: top-1 {a['top1_agreement']:.2f}, "
                f"Kendall tau {a['kendall_tau']:.3f} [{lo:.3f}, {hi:.3f}], same picks "
                f"{a['same_picks']:.2f} ({a['rounds']} rounds)"
            )
    return "\n".join(lines)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return ""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m amf_selector.demo.mjx_sketch",
        description="AMF on the MJX loop with last-layer, multi-layer and all-parameter "
        "embeddings, exact and CountSketched; writes DIR/results.json.",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--seeds", type=int, default=10, help="repetitions")
    p.add_argument("--rounds", type=int, default=10, help="fine-tuning rounds")
    p.add_argument("--tasks", type=int, default=8, help="number of tasks")
    p.add_argument("--widths", default="128,1024", help="comma-separated sketch widths k")
    p.add_argument(
        "--variants", default="", help="comma-separated subset of the arms (default: all)"
    )
    p.add_argument("--instance", help="use a running selector of this instance")
    p.add_argument("--selector-bin", type=Path, help="selector binary to start")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    args = _parser().parse_args(argv)
    widths = [int(w) for w in args.widths.split(",") if w.strip()]
    arms = variants(widths)
    if args.variants:
        wanted = {v.strip() for v in args.variants.split(",") if v.strip()}
        unknown = wanted - {a.name for a in arms}
        if unknown:
            raise SystemExit(f"unknown variants {sorted(unknown)}; known: {[a.name for a in arms]}")
        arms = [a for a in arms if a.name in wanted or a.name == "last"]
    base = ExperimentConfig(seeds=args.seeds, rounds=args.rounds)
    base = replace(base, env=replace(base.env, n_tasks=args.tasks))
    args.out.mkdir(parents=True, exist_ok=True)
    say = (lambda _m: None) if args.quiet else partial(print, flush=True)
    start = time.perf_counter()
    if args.instance:
        record = run_comparison(base, arms, widths, args.instance, say)
    else:
        with selector_process(args.selector_bin) as instance:
            record = run_comparison(base, arms, widths, instance, say)
    record["elapsed_seconds"] = time.perf_counter() - start
    record["widths"] = widths
    (args.out / "results.json").write_text(json.dumps(_jsonable(record), indent=2) + "\n")
    print(format_table(record))
    print(f"wrote {args.out / 'results.json'} in {record['elapsed_seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    exit_on_sigterm()  # children (selector, workers) stop with this process
    sys.exit(main())
