"""Stateful sessions against the independent dense reference, and their lifecycle.

A session rank must agree with ``reference_rank`` given every row opened and appended as
conditioning and the session's kappa (brute-force function-space GP, not the selector's code).
Lifecycle: owner, unknown and closed ids, bad input, client death (SIGKILL), selector restart,
expiry and limits; the selector keeps serving after each.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import amf_selector
from conftest import RunningSelector, selector_binary, stop_and_check, unique_instance
from helpers import assert_agrees, random_request, separated_request, well_separated
from reference import OBJECTIVES, reference_rank

RANK_KEYS = (
    "targets",
    "candidates",
    "candidate_block",
    "block_task",
    "target_weights",
    "target_tasks",
    "block_weight",
    "task_counts",
    "objective",
    "batch_size",
    "seed",
    "n_tasks",
)


def rank_keywords(request: dict) -> dict:
    return {k: v for k, v in request.items() if k in RANK_KEYS}


def open_like(client, request: dict, rows: np.ndarray, *, kappa: float | None = None):
    """Open a session with ``rows`` and the request's rho^2, sigma^2 and kappa rule."""
    common = {"noise_var": request.get("noise_var"), "prior_var": request.get("prior_var")}
    if kappa is not None:
        return client.open_session(rows, kappa=kappa, **common)
    if request.get("normalize", True):
        return client.open_session(rows, targets=request["targets"], **common)
    return client.open_session(rows, normalize=False, **common)


def chunks(rows: np.ndarray, seed: int) -> list[np.ndarray]:
    """Split rows into an opening chunk and appends, one of them empty."""
    rng = np.random.default_rng(seed)
    cuts = sorted(rng.integers(0, rows.shape[0] + 1, size=3).tolist())
    parts = np.split(rows, cuts)
    parts.insert(1, rows[:0])
    return parts


@pytest.mark.parametrize("i", range(20))
def test_session_rank_agrees_with_reference(client, i):
    d = (1, 8, 33, 128)[i % 4]
    n_conditioning = (0, 3 + i % 5, d + 1 + i % 7)[i % 3]
    request, ref = separated_request(
        500 + i,
        objective=OBJECTIVES[i % len(OBJECTIVES)],
        d=d,
        n_conditioning=n_conditioning,
        batch_size=(1, 3)[(i // 2) % 2],
        normalize=(i // 5) % 2 == 0,
    )
    rows = request.get("conditioning", np.zeros((0, d), np.float32))
    first, *rest = chunks(rows, i)
    with open_like(client, request, first) as session:
        for part in rest:
            session.append(part)
        assert session.rows == rows.shape[0]
        got = session.rank(**rank_keywords(request))
        assert_agrees(got, ref, where=f"session case {i}")
        # The rank did not change the session: ranking again gives the same answer.
        again = session.rank(**rank_keywords(request))
        assert again.ranking == got.ranking and again.picks.tolist() == got.picks.tolist()


@pytest.mark.parametrize("kappa", [0.37, 4.0])
def test_explicit_kappa_agrees_with_reference(client, kappa):
    for seed in range(50):
        request = random_request(900 + seed, d=16, n_conditioning=20, objective="amf")
        ref = reference_rank(**request, kappa=kappa)
        if well_separated(ref, "amf"):
            break
    with open_like(client, request, request["conditioning"][:5], kappa=kappa) as session:
        assert session.kappa == kappa
        session.append(request["conditioning"][5:])
        assert_agrees(session.rank(**rank_keywords(request)), ref, where=f"kappa {kappa}")


def adversarial_rows(kind: str, d: int, rng: np.random.Generator) -> np.ndarray:
    base = (rng.normal(size=d) / np.sqrt(d)).astype(np.float32)
    if kind == "duplicates":
        return np.repeat(base[None, :], 25, axis=0)
    if kind == "collinear":
        return (
            base[None, :] * rng.uniform(0.5, 2.0, size=(25, 1)) + 1e-4 * rng.normal(size=(25, d))
        ).astype(np.float32)
    return (rng.normal(size=(25, d)) / np.sqrt(d)).astype(np.float32)


@pytest.mark.parametrize("kind", ["duplicates", "collinear", "many_appends"])
@pytest.mark.parametrize("d", [8, 160])
def test_adversarial_sessions_agree_with_reference(client, kind, d):
    # d = 8 crosses into weight space at the third row; d = 160 stays in function space.
    rng = np.random.default_rng(hash((kind, d)) % 2**32)
    rows = adversarial_rows(kind, d, rng)
    for seed in range(100):
        request = random_request(1300 + seed, d=d, n_conditioning=0, objective="vtl", batch_size=3)
        request["conditioning"] = rows
        ref = reference_rank(**request)
        if well_separated(ref, "vtl"):
            break
    with open_like(client, request, rows[:1]) as session:
        step = 1 if kind == "many_appends" else 8
        for start in range(1, rows.shape[0], step):
            session.append(rows[start : start + step])
            session.append(rows[:0])
        got = session.rank(**rank_keywords(request))
    assert_agrees(got, ref, where=f"{kind} d={d}")


def test_owner_unknown_closed_and_bad_input(client, selector):
    rng = np.random.default_rng(3)
    request = random_request(77, d=8, n_conditioning=6, objective="amf")
    session = open_like(client, request, request["conditioning"])
    with amf_selector.Client(selector) as other:
        stranger = amf_selector.Session(other, _info(session), session.dim)
        with pytest.raises(amf_selector.RequestRejected) as err:
            stranger.rank(**rank_keywords(request))
        assert (err.value.code, err.value.field) == ("not_session_owner", "session_id")
    bad = rng.normal(size=(2, 8)).astype(np.float32)
    bad[1, 3] = np.nan
    with pytest.raises(amf_selector.RequestRejected) as err:
        session.append(bad)
    assert (err.value.code, err.value.field) == ("non_finite", "conditioning")
    with pytest.raises(amf_selector.RequestRejected) as err:
        session.append(np.ones((2, 9), np.float32))
    assert (err.value.code, err.value.field) == ("bad_shape", "conditioning")
    # Unchanged by the refused appends.
    assert_agrees(session.rank(**rank_keywords(request)), reference_rank(**request))
    session.close()
    session.close()
    reopened = amf_selector.Session(client, _info(session), session.dim)
    with pytest.raises(amf_selector.RequestRejected) as err:
        reopened.rank(**rank_keywords(request))
    assert err.value.code == "unknown_session" and "closed" in str(err.value)
    with pytest.raises(RuntimeError):
        session.rank(**rank_keywords(request))
    with pytest.raises(ValueError, match="kappa"):
        client.open_session(request["conditioning"])
    client.rank(**request)


def _info(session):
    from amf_selector._encoding import SessionInfo

    return SessionInfo(session.session_id, session.kappa, session.rows, session.bytes)


OWNER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    import amf_selector
    client = amf_selector.Client(sys.argv[1])
    s = client.open_session(np.ones((3, 4), np.float32), normalize=False)
    print(s.session_id, flush=True)
    time.sleep(600)
    """
)


def test_session_dies_with_sigkilled_client_and_with_a_restart(tmp_path):
    interval_ms = 250
    config = tmp_path / "selector.toml"
    config.write_text(
        f"[service]\ncleanup_interval_ms = {interval_ms}\n[sessions]\nidle_expiry_s = 1.0\n"
        "max_sessions = 3\n"
    )
    instance = unique_instance("sessions")
    selector = RunningSelector(selector_binary(), instance, tmp_path, ("--config", str(config)))
    selector.wait_ready()
    try:
        owner = subprocess.Popen(
            [sys.executable, "-c", OWNER_SCRIPT, instance], stdout=subprocess.PIPE, text=True
        )
        session_id = int(owner.stdout.readline())
        request = {
            "targets": np.ones((2, 4), np.float32),
            "candidates": np.ones((1, 4), np.float32),
            "candidate_block": np.zeros(1, np.uint32),
            "block_task": np.zeros(1, np.uint32),
        }
        from amf_selector._encoding import SessionInfo

        with amf_selector.Client(instance) as client:
            foreign = amf_selector.Session(client, SessionInfo(session_id, 1.0, 3, 0), 4)
            with pytest.raises(amf_selector.RequestRejected, match="another client"):
                foreign.rank(**request)
            owner.send_signal(signal.SIGKILL)
            owner.wait()
            killed = time.monotonic()
            while True:
                try:
                    foreign.rank(**request)
                except amf_selector.RequestRejected as err:
                    if err.code == "unknown_session":
                        assert "went away" in str(err)
                        break
                assert time.monotonic() - killed < 10, "the session outlived its client"
                time.sleep(0.005)
            took = time.monotonic() - killed
            print(f"session of a SIGKILLed Python client dropped after {took * 1e3:.0f} ms")
            assert took < 3 * interval_ms / 1e3 + 0.5

            # Limits and expiry.
            rows = np.ones((1, 4), np.float32)
            opened = [client.open_session(rows, normalize=False) for _ in range(3)]
            with pytest.raises(amf_selector.RequestRejected) as err:
                client.open_session(rows, normalize=False)
            assert (err.value.code, err.value.field) == ("limit_exceeded", "session_id")
            time.sleep(1.6)
            with pytest.raises(amf_selector.RequestRejected, match="expired"):
                opened[0].rank(**request)
            kept = client.open_session(rows, normalize=False)

            # A restart loses every session; the error says so.
            stop_and_check(selector)
            selector = RunningSelector(selector_binary(), instance, tmp_path)
            selector.wait_ready()
            # The client may first report the outage once (then reconnects), or carry on.
            for _ in range(2):
                try:
                    kept.rank(**request)
                except amf_selector.SelectorNotRunning:
                    continue
                except amf_selector.RequestRejected as err:
                    assert err.code == "unknown_session" and "may have restarted" in str(err)
                    break
            else:
                pytest.fail("no unknown_session error after the restart")
            kept.close()
            client.rank(**request)
    finally:
        stop_and_check(selector)
