"""The client's encoder and decoder without a selector: layout, input checks, npz, responses."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

import amf_selector
from amf_selector import _encoding as enc
from amf_selector import wire
from helpers import response_header, with_sections


def small_request(**extra):
    rng = np.random.default_rng(0)
    request = {
        "targets": rng.normal(size=(5, 3)),
        "candidates": rng.normal(size=(4, 3)),
        "candidate_block": np.array([0, 0, 1, 2]),
        "block_task": np.array([0, 2, 1]),
    }
    request.update(extra)
    return request


def test_layout_order_alignment_and_payload_bytes():
    arrays = enc.prepare_arrays(
        small_request(
            conditioning=np.ones((2, 3)),
            target_weights=np.ones(5),
            block_weight=np.ones(3),
            task_counts=np.zeros(3, dtype=np.int64),
        )
    )
    layout = enc.plan_layout({k: a.shape for k, a in arrays.items()})
    names = [s.name for s in layout.sections]
    assert names == [
        "conditioning",
        "targets",
        "target_weights",
        "candidates",
        "candidate_block",
        "block_task",
        "block_weight",
        "task_counts",
    ]
    assert layout.sections[0].offset == 0
    end = 0
    for section in layout.sections:
        assert section.offset % wire.SECTION_ALIGN == 0
        assert section.offset == (wire.align_up(end) if section.offset else 0)
        assert section.nbytes == int(np.prod(section.shape)) * section.dtype.itemsize
        end = section.offset + section.nbytes
    assert layout.payload_bytes == end
    assert layout.n_words == -(-end // 8)


def test_header_and_views_hold_the_request():
    request = small_request(target_tasks=np.array([0, 1, 2, 2, 1]))
    arrays = enc.prepare_arrays(request)
    layout = enc.plan_layout({k: a.shape for k, a in arrays.items()})
    buffer = (ctypes.c_uint64 * layout.n_words)()
    views = enc.section_views(ctypes.addressof(buffer), layout)
    enc.copy_arrays(views, arrays)
    params = enc.make_params(n_tasks=enc.default_n_tasks(arrays), batch_size=3, seed=9)
    header = wire.RequestHeader()
    enc.write_header(header, layout, params, request_id=(7 << 32) | 5)
    assert header.magic == wire.REQUEST_MAGIC == int.from_bytes(b"AMFq", "little")
    assert header.protocol_version == wire.PROTOCOL_VERSION
    assert header.request_id == (7 << 32) | 5
    assert header.kind == wire.Kind.RANK == 1
    assert header.objective == wire.Objective.AMF
    assert (header.noise_var, header.prior_var, header.temperature) == (0.0, 0.0, 0.0)
    assert (header.batch_size, header.seed, header.n_tasks, header.normalize) == (3, 9, 3, 1)
    assert header.n_sections == len(layout.sections)
    assert header.payload_bytes == layout.payload_bytes
    raw = np.frombuffer(buffer, dtype=np.uint8)
    for i, section in enumerate(layout.sections):
        entry = header.sections[i]
        assert entry.field == section.field and entry.dtype == section.dtype
        assert entry.ndim == len(section.shape)
        assert list(entry.shape) == [*section.shape, *[0] * (3 - len(section.shape))]
        chunk = raw[entry.offset : entry.offset + entry.nbytes].view(section.dtype.numpy)
        want = np.asarray(request[section.name]).astype(section.dtype.numpy).ravel()
        np.testing.assert_array_equal(chunk, want)


def test_any_float_dtype_and_memory_order_is_converted_once():
    x = np.asfortranarray(np.arange(12, dtype=np.float64).reshape(4, 3))[::-1]
    arrays = enc.prepare_arrays(small_request(targets=x, candidates=x.astype(np.float16)))
    layout = enc.plan_layout({k: a.shape for k, a in arrays.items()})
    buffer = (ctypes.c_uint64 * layout.n_words)()
    views = enc.section_views(ctypes.addressof(buffer), layout)
    enc.copy_arrays(views, arrays)
    np.testing.assert_array_equal(views["targets"], x.astype(np.float32))
    assert views["targets"].dtype == np.float32 and views["targets"].flags.c_contiguous


def test_default_n_tasks():
    assert enc.default_n_tasks(enc.prepare_arrays(small_request())) == 3
    tt = enc.prepare_arrays(small_request(target_tasks=np.array([0, 6, 0, 0, 0])))
    assert enc.default_n_tasks(tt) == 7
    counts = enc.prepare_arrays(small_request(task_counts=np.zeros(5, dtype=np.uint8)))
    assert enc.default_n_tasks(counts) == 5


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"targets": np.ones(3)}, r"targets must be a float32 array of shape \(N, d\); got 1-D"),
        ({"candidates": np.ones((2, 2, 2))}, r"candidates .* shape \(R, d\); got 3-D"),
        ({"candidate_block": np.array([0.0, 1.0])}, r"candidate_block .*integer dtype"),
        ({"block_task": np.array([0, -1, 2])}, r"block_task .*non-negative.*minimum -1"),
        ({"block_task": np.array([0, 2**32, 2])}, r"block_task .*< 2\*\*32.*maximum 4294967296"),
        ({"target_weights": np.ones((5, 1))}, r"target_weights .*shape \(N,\); got 2-D"),
        ({"targets": np.ones((2, 3), dtype=complex)}, r"targets .*real numbers"),
        ({"task_counts": np.array([True, False])}, r"task_counts .*integer dtype"),
        ({"targets": None}, r"targets is required"),
    ],
)
def test_unencodable_inputs_name_the_argument(change, match):
    with pytest.raises(ValueError, match=match):
        enc.prepare_arrays(small_request(**change))


@pytest.mark.parametrize(
    ("params", "error", "match"),
    [
        ({"objective": "best"}, ValueError, "unknown Objective 'best'"),
        ({"batch_size": 0}, ValueError, r"batch_size must be in \[1, "),
        ({"batch_size": 2.0}, TypeError, "batch_size must be an integer"),
        ({"seed": -1}, ValueError, "seed must be in"),
        ({"noise_var": 0.0}, ValueError, "noise_var = 0 cannot be sent"),
        ({"normalize": 1}, TypeError, "normalize must be a bool"),
    ],
)
def test_unencodable_params_name_the_parameter(params, error, match):
    with pytest.raises(error, match=match):
        enc.make_params(n_tasks=3, **params)


def test_values_the_wire_can_carry_are_left_to_the_selector():
    # NaN, negative weights, lengths that disagree: encodable, so the selector judges them.
    arrays = enc.prepare_arrays(
        small_request(
            targets=np.full((5, 3), np.nan),
            target_weights=np.ones(7),
            block_weight=-np.ones(3),
            candidates=np.ones((4, 9)),
        )
    )
    assert arrays["target_weights"].shape == (7,)
    assert enc.make_params(n_tasks=1, noise_var=-1.0).noise_var == -1.0


def test_npz_round_trip(tmp_path):
    request = small_request(
        conditioning=np.ones((2, 3)), target_tasks=np.array([0, 1, 2, 2, 1], dtype=np.int64)
    )
    path = tmp_path / "request.npz"
    amf_selector.save_request(
        path, objective="vtl", noise_var=0.2, batch_size=2, seed=2**63 + 5, **request
    )
    with np.load(path) as data:
        assert data["targets"].dtype == np.float32 and data["target_tasks"].dtype == np.uint32
        assert data["objective"].shape == () and str(data["objective"]) == "vtl"
        assert data["noise_var"].dtype == np.float64 and "prior_var" not in data.files
        assert data["normalize"].dtype == np.bool_
        assert int(data["n_tasks"]) == 3
    loaded = amf_selector.load_request(path)
    assert loaded["objective"] == "vtl" and loaded["noise_var"] == 0.2
    assert loaded["batch_size"] == 2 and loaded["seed"] == 2**63 + 5 and loaded["n_tasks"] == 3
    assert loaded["normalize"] is True
    for name, value in request.items():
        np.testing.assert_array_equal(loaded[name], np.asarray(value).astype(loaded[name].dtype))


_response = response_header
_with_sections = with_sections


def _good_arrays():
    return {
        wire.Field.RANKING_TASK: np.array([2, 0], dtype="<u4"),
        wire.Field.RANKING_SCORE: np.array([0.5, 0.25], dtype="<f8"),
        wire.Field.PICKS: np.array([2], dtype="<u4"),
        wire.Field.DIAG_MEAN_VARIANCE: np.array([0.1, np.nan, 0.3], dtype="<f8"),
        wire.Field.DIAG_EFFECTIVE_SAMPLE_SIZE: np.full(3, np.nan, dtype="<f8"),
        wire.Field.DIAG_TARGET_COUNT: np.array([4, 0, 2], dtype="<u4"),
    }


def test_decode_good_response():
    header = _response(request_id=42, decode_seconds=1e-6, compute_seconds=2e-3)
    buffer = _with_sections(header, _good_arrays())
    ranking = enc.decode_response(
        header, ctypes.addressof(buffer), ctypes.sizeof(buffer), request_id=42, round_trip=0.01
    )
    assert ranking.ranking == [(2, 0.5), (0, 0.25)] and ranking.best == 2
    assert ranking.picks.tolist() == [2] and ranking.request_id == 42
    assert ranking.diagnostics.n_targets.tolist() == [4, 0, 2]
    assert ranking.timings == {
        "decode": 1e-6,
        "compute": 2e-3,
        "encode": 0.0,
        "round_trip": 0.01,
    }
    buffer[0] = 0  # the arrays were copied out
    assert ranking.tasks.tolist() == [2, 0]
    assert "picks: [2]" in ranking.summary() and "Ranking(best=2" in repr(ranking)
    assert ranking.to_dict()["diagnostics"][1]["mean_posterior_variance"] is None
    again = amf_selector.Ranking.from_dict(ranking.to_dict())
    assert again.ranking == ranking.ranking


def test_rejection_names_code_field_and_message():
    header = _response(request_id=3, status=wire.ErrorCode.NON_FINITE, error_field=2)
    message = b"targets[1, 0] is NaN"
    ctypes.memmove(ctypes.addressof(header.message), message, len(message))
    with pytest.raises(amf_selector.RequestRejected) as info:
        enc.decode_response(header, 0, 0, request_id=3, round_trip=0.0)
    err = info.value
    assert (err.code, err.field, err.message) == ("non_finite", "targets", "targets[1, 0] is NaN")
    assert "'targets'" in str(err)


@pytest.mark.parametrize(
    "corrupt",
    ["magic", "request_id", "bounds", "available", "duplicate", "missing", "dtype", "n_sections"],
)
def test_malformed_responses_raise_protocol_error(corrupt):
    header = _response(request_id=5)
    arrays = _good_arrays()
    if corrupt == "missing":
        del arrays[wire.Field.PICKS]
    buffer = _with_sections(header, arrays)
    available = ctypes.sizeof(buffer)
    if corrupt == "magic":
        header.magic = wire.REQUEST_MAGIC
    elif corrupt == "request_id":
        header.request_id = 6
    elif corrupt == "bounds":
        header.sections[2].offset = header.payload_bytes
    elif corrupt == "available":
        available = 8
    elif corrupt == "duplicate":
        header.sections[1].field = wire.Field.RANKING_TASK
    elif corrupt == "dtype":
        header.sections[0].dtype = 99
    elif corrupt == "n_sections":
        header.n_sections = 17
    with pytest.raises(amf_selector.ProtocolError):
        enc.decode_response(
            header, ctypes.addressof(buffer), available, request_id=5, round_trip=0.0
        )


def test_invalid_instance_name_is_refused_before_connecting():
    with pytest.raises(ValueError, match="instance name"):
        amf_selector.Client("../x", connect_timeout=0)
