"""The client's caches against the uncached encoder and decoder they stand in for.

Every cached result is checked against what ``_encoding`` computes from scratch for the same
input (the field-by-field ``write_header``, ``padding``/``section_views`` and the validating
``decode_response``), on random inputs pushed through one shared cache, so a wrong cache hit
(two inputs that share a key but not a result) fails. Adversarial answers (one byte of a seen
section table changed, lying sizes, error statuses) must read exactly as the full decoder
reads them.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np
import pytest

import amf_selector
from amf_selector import _encoding as enc
from amf_selector import _plans, wire
from amf_selector._spin import MAX_SKIPPED_WINDOWS, SpinWindow
from amf_selector.client import Client
from helpers import response_header, with_sections

KINDS = [wire.Kind.PING, *wire.KIND_SECTIONS]
OBJECTIVES = ["amf", "vtl", "uncertainty", "uniform", "rebalance"]


def random_shapes(rng: np.random.Generator, kind: wire.Kind) -> _plans.Shapes:
    specs = wire.KIND_SECTIONS.get(kind, wire.REQUEST_SECTIONS)
    shapes = []
    for spec in specs:
        if rng.random() < 0.6:
            shapes.append(
                (spec.field.wire_name, tuple(int(n) for n in rng.integers(0, 6, len(spec.dims))))
            )
    return tuple(shapes)


def random_params(rng: np.random.Generator) -> enc.RankParams:
    def maybe_float() -> float | None:
        return None if rng.random() < 0.5 else float(rng.choice([0.1, 0.25, 2.0, 1e-3]))

    return _plans.params(
        objective=str(rng.choice(OBJECTIVES)),
        noise_var=maybe_float(),
        prior_var=maybe_float(),
        normalize=bool(rng.random() < 0.5),
        batch_size=int(rng.integers(1, 4)),
        seed=int(rng.choice([0, 1, 2**63 + 5])),
        n_tasks=int(rng.integers(0, 4)),
        temperature=maybe_float(),
        max_proxies=int(rng.integers(0, 3)),
        kernel=str(rng.choice(["rbf", "matern52"])),
    )


def test_request_plans_write_the_header_write_header_writes_byte_for_byte():
    rng = np.random.default_rng(0)
    plans = _plans.RequestPlans()
    seen = set()
    for _ in range(600):
        kind = KINDS[int(rng.integers(len(KINDS)))]
        shapes = random_shapes(rng, kind)
        params = random_params(rng)
        session_id = int(rng.choice([0, 7, 2**64 - 1]))
        kappa = float(rng.choice([0.0, 0.5, 3.0]))
        plan = plans.request(kind, shapes, params, session_id=session_id, kappa=kappa)
        seen.add(id(plan))
        request_id = int(rng.integers(0, 2**63))

        written = bytearray(b"\xab" * ctypes.sizeof(wire.RequestHeader))
        plan.write_header(memoryview(written), request_id)
        reference = wire.RequestHeader()
        ctypes.memset(ctypes.addressof(reference), 0xCD, ctypes.sizeof(reference))
        layout = enc.plan_layout(dict(shapes), kind)
        enc.write_header(
            reference, layout, params, request_id, kind, session_id=session_id, kappa=kappa
        )
        assert bytes(written) == bytes(reference), (kind, shapes, params, session_id, kappa)
        assert plan.payload.layout == layout
    assert 50 < len(seen) < 600, "the cache neither hit nor missed as expected"


def test_padding_is_exactly_what_no_section_covers_and_views_match_section_views():
    rng = np.random.default_rng(1)
    plans = _plans.RequestPlans()
    for _ in range(200):
        kind = KINDS[int(rng.integers(len(KINDS)))]
        plan = plans.payload(kind, random_shapes(rng, kind))
        total = plan.loan_bytes
        covered = np.zeros(total, dtype=bool)
        for section in plan.layout.sections:
            assert not covered[section.offset : section.offset + section.nbytes].any()
            covered[section.offset : section.offset + section.nbytes] = True
        buffer = (ctypes.c_uint8 * total)()
        ctypes.memset(buffer, 0xFF, total)
        payload = memoryview(buffer).cast("B")
        plan.zero_padding(payload)
        raw = np.frombuffer(buffer, dtype=np.uint8)
        assert (raw[~covered] == 0).all() and (raw[covered] == 0xFF).all()

        views = plan.views(payload)
        reference = enc.section_views(ctypes.addressof(buffer), plan.layout)
        assert views.keys() == reference.keys()
        for name, view in views.items():
            assert view.shape == reference[name].shape and view.dtype == reference[name].dtype
            view[...] = 3
            np.testing.assert_array_equal(reference[name], view)


def test_params_are_told_apart_by_type_and_errors_are_never_cached():
    assert _plans.params(batch_size=1, n_tasks=1) == enc.make_params(batch_size=1, n_tasks=1)
    with pytest.raises(TypeError, match="batch_size"):
        _plans.params(batch_size=True, n_tasks=1)
    assert _plans.params(seed=2, n_tasks=1).seed == 2
    with pytest.raises(TypeError, match="seed"):
        _plans.params(seed=2.0, n_tasks=1)
    with pytest.raises(TypeError, match="seed"):
        _plans.params(seed=[2], n_tasks=1)  # unhashable: the uncached path names it
    for _ in range(2):
        with pytest.raises(ValueError, match="noise_var"):
            _plans.params(noise_var=0.0, n_tasks=1)
    rng = np.random.default_rng(2)
    for _ in range(200):
        kwargs = dict(
            objective=str(rng.choice(OBJECTIVES)),
            batch_size=int(rng.integers(1, 3)),
            n_tasks=int(rng.integers(0, 3)),
            noise_var=None if rng.random() < 0.5 else 0.5,
        )
        assert _plans.params(**kwargs) == enc.make_params(**kwargs)


def test_memory_views_are_made_once_per_address_and_size():
    buffer = (ctypes.c_uint8 * 64)()
    memory = _plans.MemoryViews()
    address = ctypes.addressof(buffer)
    view = memory.at(address, 64)
    assert memory.at(address, 64) is view and memory.at(address, 32) is not view
    view[3] = 9
    assert buffer[3] == 9
    memory.clear()
    assert memory.at(address, 64) is not view


# ----------------------------------------------------------------------------------------------
# Responses


def encode_response(
    request_id: int, arrays: dict[wire.Field, np.ndarray], **fields: int | float
) -> tuple[wire.ResponseHeader, ctypes.Array]:
    """Return a header and a payload laid out like the selector's for ``arrays``."""
    header = response_header(request_id, **fields)
    return header, with_sections(header, arrays)


def random_answer(rng: np.random.Generator) -> tuple[dict[wire.Field, np.ndarray], int]:
    n_tasks = int(rng.integers(1, 6))
    ranked = int(rng.integers(0, n_tasks + 1))
    arrays = {
        wire.Field.RANKING_TASK: rng.permutation(n_tasks)[:ranked].astype("<u4"),
        wire.Field.RANKING_SCORE: rng.standard_normal(ranked),
        wire.Field.PICKS: rng.integers(0, n_tasks, int(rng.integers(1, 4))).astype("<u4"),
        wire.Field.DIAG_MEAN_VARIANCE: rng.random(n_tasks),
        wire.Field.DIAG_EFFECTIVE_SAMPLE_SIZE: np.where(rng.random(n_tasks) < 0.3, np.nan, 2.0),
        wire.Field.DIAG_TARGET_COUNT: rng.integers(0, 9, n_tasks).astype("<u4"),
        wire.Field.COMPUTE_DEVICE: np.array(int(rng.integers(0, 2)), dtype="<u4"),
        wire.Field.CROSS_PRECISION: np.array(int(rng.integers(0, 3)), dtype="<u4"),
        wire.Field.DEVICE_FALLBACK: np.array(int(rng.integers(0, 3)), dtype="<u4"),
    }
    if rng.random() < 0.3:
        arrays[wire.Field.KERNEL_RESIDUAL] = np.array(rng.random() * 1e-10)
        arrays[wire.Field.FEATURE_RANK] = np.array(int(rng.integers(1, 99)), dtype="<u4")
    mode = int(rng.random() < 0.3)
    if mode:
        arrays[wire.Field.SCORE_STDERR] = rng.random(ranked)
        arrays[wire.Field.SAMPLED_TARGETS] = np.array(float(rng.integers(1, 100)))
        arrays[wire.Field.TOTAL_TARGETS] = np.array(1000.0)
        arrays[wire.Field.TOP_PICK_CONFIDENCE] = np.array(rng.random())
    order = list(arrays)
    rng.shuffle(order)
    return {field: arrays[field] for field in order}, mode


def outcome(decode) -> tuple[str, object]:
    """Return ``("ok", ranking)`` of a decode call, or its error's type and text."""
    try:
        return "ok", decode()
    except (amf_selector.ProtocolError, amf_selector.RequestRejected, ValueError) as err:
        return type(err).__name__, str(err)


def same_ranking(a: amf_selector.Ranking, b: amf_selector.Ranking) -> None:
    for name in ("tasks", "scores", "picks"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.flags.writeable
        np.testing.assert_array_equal(x, y)
    for name in ("mean_posterior_variance", "effective_sample_size", "n_targets"):
        np.testing.assert_array_equal(getattr(a.diagnostics, name), getattr(b.diagnostics, name))
    assert (a.mode, a.timings, a.request_id, a.feature_rank) == (
        b.mode,
        b.timings,
        b.request_id,
        b.feature_rank,
    )
    assert a.kernel_residual == b.kernel_residual or (
        math.isnan(a.kernel_residual) and math.isnan(b.kernel_residual)
    )
    assert (a.device, a.cross_precision, a.device_fallback) == (
        b.device,
        b.cross_precision,
        b.device_fallback,
    )
    assert (a.sampling is None) == (b.sampling is None)
    if a.sampling is not None and b.sampling is not None:
        assert a.sampling.to_dict() == b.sampling.to_dict()


def compare(reader: _plans.ResponseReader, header, buffer, available: int, request_id: int):
    address = ctypes.addressof(header)
    fast = outcome(
        lambda: reader.ranking(
            address,
            ctypes.addressof(buffer),
            available,
            request_id=request_id,
            round_trip=0.5,
        )
    )
    full = outcome(
        lambda: enc.decode_response(
            header, ctypes.addressof(buffer), available, request_id=request_id, round_trip=0.5
        )
    )
    assert fast[0] == full[0], (fast, full)
    if fast[0] == "ok":
        same_ranking(fast[1], full[1])  # type: ignore[arg-type]
    else:
        assert fast[1] == full[1]
    return fast


def test_cached_answers_read_like_the_full_decoder_on_random_answers():
    rng = np.random.default_rng(3)
    reader = _plans.ResponseReader(_plans.MemoryViews())
    answers = [random_answer(rng) for _ in range(12)]
    for i in range(300):
        arrays, mode = answers[int(rng.integers(len(answers)))]
        # Same structure, new values: the cached plan must read this answer's values.
        arrays = {f: (a + i if a.dtype.kind == "f" else a) for f, a in arrays.items()}
        header, buffer = encode_response(
            i, arrays, mode=mode, decode_seconds=i * 1e-6, compute_seconds=2e-3
        )
        kind, _ = compare(reader, header, buffer, ctypes.sizeof(buffer), i)
        assert kind == "ok"


@pytest.mark.parametrize("seed", range(6))
def test_a_changed_byte_of_a_seen_answer_reads_like_the_full_decoder(seed):
    rng = np.random.default_rng(10 + seed)
    reader = _plans.ResponseReader(_plans.MemoryViews())
    arrays, mode = random_answer(rng)
    header, buffer = encode_response(1, arrays, mode=mode)
    assert compare(reader, header, buffer, ctypes.sizeof(buffer), 1)[0] == "ok"
    table = wire.ResponseHeader.sections.offset
    table_end = table + header.n_sections * ctypes.sizeof(wire.SectionEntry)
    pristine = bytes(header)
    for trial in range(200):
        ctypes.memmove(ctypes.addressof(header), pristine, len(pristine))
        available = ctypes.sizeof(buffer)
        request_id = 1
        if trial % 4 == 0:
            # The envelope and sizes.
            change = int(rng.integers(7))
            if change == 0:
                header.magic ^= 1 << int(rng.integers(32))
            elif change == 1:
                request_id = 2
            elif change == 2:
                header.status = int(rng.integers(1, 18))
            elif change == 3:
                header.protocol_version += 1
            elif change == 4:
                header.payload_bytes = int(rng.integers(0, header.payload_bytes + 64))
            elif change == 5:
                header.n_sections = int(rng.integers(0, 20))
            else:
                available = int(rng.integers(0, available))
        elif trial % 4 == 1:
            header.mode = int(rng.integers(0, 3))
        else:
            # One random byte of the section table (a field, dtype, ndim, shape, offset, size).
            raw = (ctypes.c_uint8 * len(pristine)).from_address(ctypes.addressof(header))
            position = int(rng.integers(table, table_end))
            raw[position] ^= 1 << int(rng.integers(8))
        compare(reader, header, buffer, available, request_id)


def test_the_ping_ack_reads_like_decode_ack():
    reader = _plans.ResponseReader(_plans.MemoryViews())
    header, _ = encode_response(7, {})
    assert reader.ack(ctypes.addressof(header), request_id=7, round_trip=0.25) == 0.25
    header.status = wire.ErrorCode.BAD_SECTION
    header.error_field = wire.Field.PAYLOAD
    with pytest.raises(amf_selector.RequestRejected) as info:
        reader.ack(ctypes.addressof(header), request_id=7, round_trip=0.25)
    assert (info.value.code, info.value.field) == ("bad_section", "payload")
    header.status = 0
    with pytest.raises(amf_selector.ProtocolError, match="request id"):
        reader.ack(ctypes.addressof(header), request_id=8, round_trip=0.25)


# ----------------------------------------------------------------------------------------------
# The client's spin window


@pytest.mark.parametrize(
    ("spin_us", "error", "match"),
    [
        (-1, ValueError, r"spin_us must be in \[0, 10000\]"),
        (20_000, ValueError, "10000"),
        ("50", TypeError, "spin_us"),
        (True, TypeError, "spin_us"),
    ],
)
def test_a_bad_spin_window_is_refused_naming_it(spin_us, error, match):
    with pytest.raises(error, match=match):
        Client("nobody-serves-this", spin_us=spin_us, connect_timeout=0)


def test_the_spin_window_environment_variable_is_checked(monkeypatch):
    monkeypatch.setenv("AMF_SELECTOR_SPIN_US", "lots")
    with pytest.raises(ValueError, match="AMF_SELECTOR_SPIN_US"):
        Client("nobody-serves-this", connect_timeout=0)


def test_spin_windows_that_miss_are_skipped_ever_more_until_one_catches():
    window = SpinWindow(1e-4)
    calls = []

    def never() -> None:
        calls.append(1)
        return None

    # Miss, skip 1, miss, skip 2, miss, skip 4, miss, skip 8: "polled" marks the misses.
    polled = []
    for _ in range(1 + 1 + 1 + 2 + 1 + 4 + 1 + 8):
        before = len(calls)
        assert window.poll(never) is None
        polled.append(len(calls) > before)
    expected = [True, False, True, False, False, True] + [False] * 4 + [True] + [False] * 8
    assert polled == expected
    for _ in range(300):
        window.poll(never)
    # Capped: at most 64 skipped windows between two polls.
    streak, longest = 0, 0
    for _ in range(300):
        before = len(calls)
        window.poll(never)
        streak = 0 if len(calls) > before else streak + 1
        longest = max(longest, streak)
    assert longest == MAX_SKIPPED_WINDOWS
    # A window that catches its answer ends the backing off: the next one polls at once.
    while window.poll(lambda: "answer") is None:
        pass
    before = len(calls)
    window.poll(never)
    assert len(calls) > before
    assert SpinWindow(0.0).poll(lambda: "answer") is None, "a zero window never polls"


def test_built_rankings_are_the_dataclasses_their_constructors_make():
    from amf_selector.result import Ranking, Sampling, TaskDiagnostics, built

    diag = dict(
        mean_posterior_variance=np.ones(2), effective_sample_size=np.ones(2), n_targets=np.ones(2)
    )
    sampling = dict(
        sampled_targets=3, total_targets=9, score_stderr=np.ones(1), top_pick_confidence=0.9
    )
    for cls, values in ((TaskDiagnostics, diag), (Sampling, sampling)):
        assert vars(built(cls, **values)) == vars(cls(**values))
    ranking = dict(
        tasks=np.array([1]),
        scores=np.array([0.5]),
        picks=np.array([1]),
        diagnostics=TaskDiagnostics(**diag),
        mode="sampled",
        timings={"round_trip": 1e-5},
        request_id=3,
        kernel_residual=0.0,
        feature_rank=None,
        sampling=Sampling(**sampling),
        device="cuda",
        cross_precision="tf32",
        device_fallback="none",
        embedding_space=None,
    )
    fast, slow = built(Ranking, **ranking), Ranking(**ranking)
    assert type(fast) is Ranking and vars(fast) == vars(slow) and repr(fast) == repr(slow)
    with pytest.raises(AttributeError):
        fast.mode = "exact"  # type: ignore[misc]  # still frozen
    del ranking["sampling"]
    with pytest.raises(TypeError, match="sampling"):
        built(Ranking, **ranking)
    with pytest.raises(TypeError, match="extra"):
        built(Ranking, **ranking, sampling=None, extra=1)
