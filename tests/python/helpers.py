"""Shared helpers of the pytest suite: random requests, agreement checks, hand-made answers."""

from __future__ import annotations

import ctypes
import math
from typing import Any

import numpy as np

from amf_selector import Ranking, wire
from reference import GP_OBJECTIVES, OBJECTIVES, ReferenceResult, reference_rank

#: Relative tolerance of scores and variances against the float64 reference (f32 inputs).
SCORE_RTOL = 1e-4
#: Scores closer than this (relative) count as a near-tie; generated requests avoid them.
TIE_GAP = 1e-3


def random_request(
    seed: int,
    *,
    objective: str | None = None,
    d: int | None = None,
    n_tasks: int | None = None,
    n_conditioning: int | None = None,
    batch_size: int | None = None,
    normalize: bool | None = None,
    max_targets: int = 60,
) -> dict[str, Any]:
    """Draw one random ``rank`` request (keyword arguments of ``Client.rank``).

    Tasks have 0 to 3 blocks of 1 to 5 rows (a task without blocks is not ranked), weights
    include zeros (every task keeps one positive block weight), rows have norms near 1.
    Unset parameters are drawn from ``seed``.
    """
    rng = np.random.default_rng(seed)
    d = int(rng.choice([1, 8, 33, 128])) if d is None else d
    n_tasks = int(rng.integers(1, 7)) if n_tasks is None else n_tasks
    objective = OBJECTIVES[int(rng.integers(len(OBJECTIVES)))] if objective is None else objective
    batch_size = int(rng.choice([1, 3])) if batch_size is None else batch_size
    normalize = bool(rng.integers(2)) if normalize is None else normalize
    if n_conditioning is None:
        n_conditioning = int(rng.choice([0, int(rng.integers(1, 10)), d + int(rng.integers(1, 8))]))

    def rows(n: int) -> np.ndarray:
        centre = rng.normal(size=d)
        x = centre + 0.7 * rng.normal(size=(n, d))
        return (x / math.sqrt(d)).astype(np.float32)

    n_targets = int(rng.integers(5, max_targets + 1))
    target_tasks = rng.integers(0, n_tasks, size=n_targets).astype(np.uint32)
    targets = rows(n_targets)
    target_weights = rng.uniform(0.2, 2.0, size=n_targets).astype(np.float32)
    target_weights[rng.random(n_targets) < 0.15] = 0.0
    if target_weights.sum() == 0:
        target_weights[0] = 1.0

    blocks_per_task = rng.integers(0, 4, size=n_tasks)
    blocks_per_task[int(rng.integers(n_tasks))] = max(1, blocks_per_task.max())
    block_task = np.repeat(np.arange(n_tasks, dtype=np.uint32), blocks_per_task)
    n_blocks = block_task.size
    block_sizes = rng.integers(1, 6, size=n_blocks)
    candidate_block = np.repeat(np.arange(n_blocks, dtype=np.uint32), block_sizes)
    candidates = rows(int(block_sizes.sum()))
    block_weight = rng.uniform(0.1, 3.0, size=n_blocks).astype(np.float32)
    for c in range(n_tasks):
        ks = np.flatnonzero(block_task == c)
        if ks.size > 1:
            block_weight[ks[rng.random(ks.size) < 0.3]] = 0.0
            if block_weight[ks].max() == 0:
                block_weight[ks[0]] = 1.0

    request: dict[str, Any] = {
        "targets": targets,
        "candidates": candidates,
        "candidate_block": candidate_block,
        "block_task": block_task,
        "objective": objective,
        "batch_size": batch_size,
        "normalize": normalize,
        "n_tasks": n_tasks,
        "seed": int(rng.integers(0, 2**63)),
    }
    if n_conditioning:
        request["conditioning"] = rows(n_conditioning)
    if rng.random() < 0.7:
        request["target_weights"] = target_weights
    if rng.random() < 0.8:
        request["target_tasks"] = target_tasks
    if rng.random() < 0.7:
        request["block_weight"] = block_weight
    if objective == "rebalance" or rng.random() < 0.3:
        request["task_counts"] = rng.integers(0, 4, size=n_tasks).astype(np.uint32)
    choice = int(rng.integers(3))
    if choice == 1:
        request["noise_var"] = float(rng.choice([0.02, 0.5]))
    if int(rng.integers(3)) == 1:
        request["prior_var"] = float(rng.choice([0.5, 2.0]))
    return request


def well_separated(ref: ReferenceResult, objective: str) -> bool:
    """Whether the reference's ranking and every greedy pick are clear of near-ties."""
    if objective not in GP_OBJECTIVES:
        return True
    return ref.rank_gap > TIE_GAP and all(g > TIE_GAP for g in ref.pick_gaps)


def separated_request(seed: int, **overrides: Any) -> tuple[dict[str, Any], ReferenceResult]:
    """Draw random requests from ``seed`` on until one is clear of near-ties."""
    for attempt in range(200):
        request = random_request(seed * 1000 + attempt, **overrides)
        ref = reference_rank(**request)
        if well_separated(ref, request["objective"]):
            return request, ref
    raise RuntimeError(f"no well-separated request found from seed {seed}")


def assert_agrees(got: Ranking, ref: ReferenceResult, *, where: str = "") -> None:
    """Check a selector answer against the reference: order, picks, scores, diagnostics."""
    tag = f"[{where}] " if where else ""
    assert got.tasks.tolist() == ref.tasks.tolist(), (
        f"{tag}ranking differs: got {got.ranking}, reference {ref.ranking}"
    )
    assert got.picks.tolist() == ref.picks, (
        f"{tag}picks differ: got {got.picks.tolist()}, reference {ref.picks}"
    )
    scale = float(np.max(np.abs(ref.scores), initial=0.0))
    np.testing.assert_allclose(
        got.scores,
        ref.scores,
        rtol=SCORE_RTOL,
        atol=SCORE_RTOL * 1e-2 * scale,
        err_msg=f"{tag}scores differ",
    )
    diag = got.diagnostics
    assert diag.n_targets.tolist() == ref.n_targets.tolist(), f"{tag}diagnostic n_targets differ"
    np.testing.assert_allclose(
        diag.mean_posterior_variance,
        ref.mean_posterior_variance,
        rtol=SCORE_RTOL,
        atol=1e-7,
        equal_nan=True,
        err_msg=f"{tag}mean posterior variances differ",
    )
    assert np.all(np.isnan(diag.effective_sample_size)), (
        f"{tag}generic requests have no effective sample size; got {diag.effective_sample_size}"
    )


def response_header(request_id: int = 1, **fields: Any) -> wire.ResponseHeader:
    """Return a success header answering ``request_id``, with ``fields`` set on top."""
    header = wire.ResponseHeader()
    header.magic = wire.RESPONSE_MAGIC
    header.protocol_version = wire.PROTOCOL_VERSION
    header.request_id = request_id
    for key, value in fields.items():
        setattr(header, key, value)
    return header


_WIRE_DTYPES = {"u4": wire.DType.U32, "f8": wire.DType.F64, "f4": wire.DType.F32}


def with_sections(header: wire.ResponseHeader, arrays: dict[wire.Field, np.ndarray]) -> Any:
    """Lay ``arrays`` out like the selector (0-d arrays are scalars); return the payload buffer.

    Fills the header's section table, ``n_sections`` and ``payload_bytes``.
    """
    placed, end = [], 0
    for field, array in arrays.items():
        offset = wire.align_up(end) if placed else 0
        placed.append((field, array, offset))
        end = offset + array.nbytes
    buffer = (ctypes.c_uint64 * max(1, -(-end // 8)))()
    raw = np.frombuffer(buffer, dtype=np.uint8)
    for i, (field, array, offset) in enumerate(placed):
        entry = header.sections[i]
        entry.field = field
        entry.dtype = _WIRE_DTYPES[array.dtype.str[1:]]
        entry.ndim = array.ndim
        for k, extent in enumerate(array.shape):
            entry.shape[k] = extent
        entry.offset = offset
        entry.nbytes = array.nbytes
        raw[offset : offset + array.nbytes] = np.ascontiguousarray(array).reshape(-1).view(np.uint8)
    header.n_sections = len(placed)
    header.payload_bytes = end
    return buffer


def proc_stat_fields(pid: int | str) -> list[str] | None:
    """Return the fields of ``/proc/PID/stat`` after the command name, or None if it has ended.

    Field 0 is the state (``Z`` for a zombie), 1 the parent pid, 11 and 12 utime and stime in
    clock ticks (``proc(5)`` numbers them from 3).
    """
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return None
