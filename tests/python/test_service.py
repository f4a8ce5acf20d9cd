"""The client against a running selector: errors, loans, concurrency, lifecycle."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import amf_selector
from conftest import unique_instance
from helpers import assert_agrees, separated_request
from reference import reference_rank

HERE = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def good():
    return separated_request(1, objective="amf", d=8, n_conditioning=5, batch_size=3, n_tasks=4)


def _nan_targets(r):
    r["targets"] = r["targets"].copy()
    r["targets"][1, 2] = np.nan
    return "targets"


def _task_out_of_range(r):
    r["block_task"] = r["block_task"].copy()
    r["block_task"][-1] = r["n_tasks"]
    return "block_task"


def _short_target_weights(r):
    r["target_weights"] = np.ones(r["targets"].shape[0] - 1, np.float32)
    return "target_weights"


def _negative_block_weight(r):
    r["block_weight"] = np.ones(r["block_task"].shape[0], np.float32)
    r["block_weight"][0] = -0.5
    return "block_weight"


def _inf_conditioning(r):
    r["conditioning"] = r["conditioning"].copy()
    r["conditioning"][0, 0] = np.inf
    return "conditioning"


def _decreasing_candidate_block(r):
    r["candidate_block"] = r["candidate_block"][::-1].copy()
    return "candidate_block"


def _dim_mismatch(r):
    r["candidates"] = np.ones((r["candidates"].shape[0], r["targets"].shape[1] + 1), np.float32)
    return "candidates"


def _negative_noise(r):
    r["noise_var"] = -1.0
    return "noise_var"


def _batch_over_limit(r):
    r["batch_size"] = 1_000_000
    return "batch_size"


def _unknown_task_count(r):
    r["task_counts"] = np.zeros(r["n_tasks"] + 2, np.uint32)
    return "task_counts"


@pytest.mark.parametrize(
    "corrupt",
    [
        _nan_targets,
        _task_out_of_range,
        _short_target_weights,
        _negative_block_weight,
        _inf_conditioning,
        _decreasing_candidate_block,
        _dim_mismatch,
        _negative_noise,
        _batch_over_limit,
        _unknown_task_count,
    ],
    ids=lambda f: f.__name__.strip("_"),
)
def test_bad_input_is_rejected_naming_the_field_and_the_next_request_succeeds(
    client, good, corrupt
):
    request, ref = good
    bad = dict(request)
    field = corrupt(bad)
    with pytest.raises(amf_selector.RequestRejected) as info:
        client.rank(**bad)
    err = info.value
    assert err.field == field, f"rejected {err.code!r} naming {err.field!r}: {err.message}"
    assert field in str(err) and err.message
    assert_agrees(client.rank(**request), ref, where="after a rejected request")


def test_selector_not_running_is_reported_within_connect_timeout():
    instance = unique_instance("nobody")
    start = time.monotonic()
    with pytest.raises(amf_selector.SelectorNotRunning) as info:
        amf_selector.Client(instance, connect_timeout=0.5)
    waited = time.monotonic() - start
    assert 0.4 <= waited < 2.5
    assert f"amf-selector serve --instance {instance}" in str(info.value)


def filled_loan(client, request):
    """Loan a request of ``request``'s shapes and write its arrays in."""
    n, d = request["targets"].shape
    req = client.loan(
        n_targets=n,
        n_candidates=request["candidates"].shape[0],
        dim=d,
        n_blocks=request["block_task"].shape[0],
        n_tasks=request["n_tasks"],
        n_conditioning=request["conditioning"].shape[0],
        target_weights="target_weights" in request,
        target_tasks="target_tasks" in request,
        block_weight="block_weight" in request,
        task_counts="task_counts" in request,
    )
    for name in amf_selector._encoding.ARRAY_NAMES:
        if name in request:
            np.copyto(getattr(req, name), request[name], casting="unsafe")
    return req


def test_loan_path_gives_the_same_answer_as_rank(client, good):
    request, ref = good
    with filled_loan(client, request) as req:
        kept = req.targets
        assert kept.flags.writeable and not req.released
        got = req.send(
            objective=request["objective"],
            batch_size=request["batch_size"],
            normalize=request["normalize"],
            seed=request["seed"],
            noise_var=request.get("noise_var"),
            prior_var=request.get("prior_var"),
        )
        assert req.released
        with pytest.raises(RuntimeError, match="loan was released"):
            req.targets  # noqa: B018 - the accessor itself must raise
        with pytest.raises(RuntimeError, match="loan was released"):
            req.send()
        assert not kept.flags.writeable
    direct = client.rank(**request)
    assert got.ranking == direct.ranking and got.picks.tolist() == direct.picks.tolist()
    assert_agrees(got, ref, where="loan path")


def test_loan_send_passes_the_precision_and_refuses_an_unknown_one(client, good):
    request, _ = good
    scalars = {key: request[key] for key in ("objective", "batch_size", "normalize", "seed")} | {
        key: request.get(key) for key in ("noise_var", "prior_var")
    }
    with filled_loan(client, request) as req:
        got = req.send(**scalars, precision="f64")
    direct = client.rank(**request, precision="f64")
    assert got.ranking == direct.ranking and got.picks.tolist() == direct.picks.tolist()
    with filled_loan(client, request) as req, pytest.raises(ValueError, match="f16"):
        req.send(**scalars, precision="f16")


def test_loan_released_without_send_and_missing_optional_arrays(client):
    with client.loan(n_targets=3, n_candidates=2, dim=4, n_blocks=1, n_tasks=1) as req:
        assert req.targets.shape == (3, 4) and req.targets.dtype == np.float32
        assert req.candidate_block.dtype == np.uint32
        assert req.conditioning.shape == (0, 4)
        with pytest.raises(ValueError, match="target_weights=True"):
            req.target_weights  # noqa: B018
    with pytest.raises(RuntimeError, match="loan was released"):
        req.block_task  # noqa: B018
    req.release()  # idempotent
    # Loans are returned: many in a row do not exhaust the client.
    for _ in range(20):
        client.loan(n_targets=1, n_candidates=1, dim=1, n_blocks=1, n_tasks=1).release()


def test_loan_writes_in_place_from_a_torch_like_producer(client):
    class FakeTensor:
        """Something np.asarray reads, like a CPU torch tensor."""

        def __init__(self, array):
            self.array = array

        def __array__(self, dtype=None, copy=None):
            return self.array if dtype is None else self.array.astype(dtype)

    request = {
        "targets": FakeTensor(np.eye(3, dtype=np.float64)),
        "candidates": FakeTensor(np.eye(3, dtype=np.float64)[::-1]),
        "candidate_block": np.array([0, 1, 2], dtype=np.int64),
        "block_task": np.array([2, 1, 0], dtype=np.uint8),
        "objective": "vtl",
    }
    got = client.rank(**request)
    ref = reference_rank(
        **{k: (v.array if isinstance(v, FakeTensor) else v) for k, v in request.items()}
    )
    assert_agrees(got, ref, where="array-like inputs")


def test_ranking_helpers(client, good):
    request, ref = good
    got = client.rank(**request)
    assert got.best == ref.tasks[0]
    assert [t for t, _ in got.ranking] == ref.tasks.tolist()
    table = got.summary()
    assert "task" in table and "picks:" in table and str(got.best) in table
    assert repr(got).startswith("Ranking(best=")
    assert got.timings["round_trip"] > 0 and got.timings["compute"] >= 0
    with pytest.raises(AttributeError):
        got.tasks = None  # frozen


def test_uniform_is_reproducible_from_the_seed(client, good):
    request, _ = good
    request = dict(request, objective="uniform", batch_size=16)
    request["seed"] = 12345
    a = client.rank(**request)
    b = client.rank(**request)
    assert a.picks.tolist() == b.picks.tolist() == reference_rank(**request).picks
    assert np.all(a.scores == 0)


def test_four_client_processes_at_once(selector, python_exe):
    procs = [
        subprocess.Popen(
            [
                python_exe,
                str(HERE / "mp_worker.py"),
                "--instance",
                selector,
                "--seed",
                str(s),
                "--count",
                "50",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for s in range(4)
    ]
    reports = []
    for proc in procs:
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"worker failed ({proc.returncode}):\n{out}\n{err}"
        reports.append(json.loads(out.strip().splitlines()[-1]))
    assert [r["ok"] for r in reports] == [50] * 4
    assert len({r["pid"] for r in reports}) == 4


def test_timeout_while_the_selector_is_paused(fresh_selector):
    request, ref = separated_request(2, objective="vtl", d=8)
    with amf_selector.Client(fresh_selector.instance, timeout=1.0) as client:
        assert_agrees(client.rank(**request), ref, where="before pause")
        os.kill(fresh_selector.proc.pid, signal.SIGSTOP)
        try:
            start = time.monotonic()
            with pytest.raises(amf_selector.SelectorTimeout) as info:
                client.rank(**request)
            assert 0.9 <= time.monotonic() - start < 3.0
            assert "request id" in str(info.value)
        finally:
            os.kill(fresh_selector.proc.pid, signal.SIGCONT)


def test_selector_keeps_serving_after_sigstop_sigcont(fresh_selector):
    # A paused selector (Ctrl-Z, a debugger) must carry on when resumed: SIGCONT interrupts its
    # blocking wait (EINTR) but is no termination request.
    request, ref = separated_request(2, objective="vtl", d=8)
    pid = fresh_selector.proc.pid
    with amf_selector.Client(fresh_selector.instance, timeout=1.0) as client:
        # Idle pause first, then a pause with a request outstanding (it times out).
        for outstanding in (False, True):
            os.kill(pid, signal.SIGSTOP)
            try:
                if outstanding:
                    with pytest.raises(amf_selector.SelectorTimeout):
                        client.rank(**request)
                else:
                    time.sleep(0.2)
            finally:
                os.kill(pid, signal.SIGCONT)
            time.sleep(0.3)
            assert fresh_selector.proc.poll() is None, (
                f"selector exited ({fresh_selector.proc.returncode}) after SIGSTOP + SIGCONT "
                f"(request outstanding: {outstanding}):\n{fresh_selector.stderr_text()}"
            )
        client.timeout = 30.0
        # The late answer to the timed-out request must not be taken for this one.
        assert_agrees(client.rank(**request), ref, where="after resume")


def test_selector_stopping_is_reported_at_once(fresh_selector):
    request, ref = separated_request(5, d=8)
    with amf_selector.Client(fresh_selector.instance, timeout=20.0) as client:
        assert_agrees(client.rank(**request), ref, where="before stop")
        assert fresh_selector.stop() == 0
        start = time.monotonic()
        with pytest.raises(amf_selector.SelectorNotRunning, match="went away"):
            client.rank(**request)
        assert time.monotonic() - start < 2.0


def test_stored_request_round_trips_through_the_service(client, tmp_path, good):
    request, ref = good
    path = tmp_path / "stored.npz"
    amf_selector.save_request(path, **request)
    assert_agrees(client.rank(**amf_selector.load_request(path)), ref, where="npz round trip")


def test_requests_larger_than_the_initial_segment_grow_it(selector):
    request, ref = separated_request(4, objective="amf", d=128, n_conditioning=200)
    with amf_selector.Client(selector, max_request_bytes=1024) as small:
        for _ in range(3):
            assert_agrees(small.rank(**request), ref, where="grown segment")


def test_ping(client):
    assert 0 < client.ping() < 5.0
    assert 0 < client.ping(payload_bytes=1 << 20) < 5.0


def test_selector_exits_zero_on_sigterm_after_serving(fresh_selector):
    request, _ = separated_request(3, d=1)
    with amf_selector.Client(fresh_selector.instance) as client:
        client.rank(**request)
    assert fresh_selector.stop() == 0


def test_example_runs_against_the_selector(selector, python_exe):
    proc = subprocess.run(
        [python_exe, "-m", "amf_selector.examples.synthetic", "--instance", selector],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "picks:" in proc.stdout and "rank" in proc.stdout


def test_example_help():
    proc = subprocess.run(
        [sys.executable, "-m", "amf_selector.examples.synthetic", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0 and "--instance" in proc.stdout


def test_offline_cli_rejects_bad_input_naming_the_field(selector_bin, tmp_path, good):
    request, _ = good
    bad = dict(request)
    _nan_targets(bad)
    npz = tmp_path / "bad.npz"
    amf_selector.save_request(npz, **bad)
    proc = subprocess.run(
        [str(selector_bin), "rank", "--input", str(npz), "--output", str(tmp_path / "o.json")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0
    assert "targets" in proc.stderr
