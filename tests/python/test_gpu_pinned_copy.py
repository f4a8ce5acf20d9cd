"""PinnedCopy and the JAX producer's copy step on a CPU: async bookkeeping and the fallbacks.

A :class:`gpu_fakes.FakeBinding` does each queued copy only when the copy step waits for it, so
rows the step forgot to wait for stay poisoned; loans are real (real selector, real shared
memory). The real CUDA copies are tested on a GPU (tests/torch/test_gpu_copy.py).
"""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amf_selector.gpu import PinnedCopy, PinnedSegments, pinned_copy
from amf_selector.jax import Embedder
from amf_selector.jax.embeddings import init_dense_gaussian_head
from gpu_fakes import CountingRegistrar, FakeBinding, FakeDeviceArray, small_loan

POISON = np.float32(np.nan)


@pytest.fixture
def tiny_cells():
    """Yield a registry of one-page cells: every chunk's copy is split many times."""
    segments = PinnedSegments(cell_bytes=4096, unmap_hook=False)
    yield segments
    segments.close()


def _chunks(rng, n, d, chunk):
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        rows = rng.standard_normal((chunk, d)).astype(np.float32)  # padded like JAX's last
        yield start, stop, rows


@pytest.mark.parametrize("n,d,chunk", [(1000, 37, 128), (257, 1024, 64), (5, 3, 8)])
def test_async_chunks_land_byte_for_byte_split_at_every_cell(client, tiny_cells, n, d, chunk):
    rng = np.random.default_rng(n + d)
    binding = FakeBinding()
    with small_loan(client, n, d) as req:
        out = req.targets
        out.fill(POISON)
        copy = PinnedCopy(out, segments=tiny_cells, binding=binding)
        copy.prepare(d)
        want = np.full_like(out, POISON)
        for start, stop, rows in _chunks(rng, n, d, chunk):
            copy(start, stop, FakeDeviceArray(rows))
            want[start:stop] = rows[: stop - start]
            assert binding.stream.queue, "the chunk's copy should still be in flight"
        copy.close()
        assert copy.mode == "pinned" and copy.fallback_reason is None
        np.testing.assert_array_equal(out, want)  # NaN-poisoned: every element written
        assert not binding.stream.queue
    assert binding.uncovered == [], "a piece crossed a registration boundary"
    assert binding.max_chunks_in_flight == 1  # double-buffered: one copy, one computation
    assert binding.producer_waits == -(-n // chunk)
    assert sum(nbytes for _, nbytes in binding.pieces) == n * d * 4
    if n * d * 4 > 4096:
        assert len(binding.pieces) > -(-n // chunk)  # split at page-sized cells


def test_close_waits_for_the_copy_in_flight_when_the_producer_fails(client, tiny_cells):
    binding = FakeBinding()
    with small_loan(client, 300, 16) as req:
        out = req.targets
        out.fill(POISON)
        copy = PinnedCopy(out, segments=tiny_cells, binding=binding)
        rows = np.arange(100 * 16, dtype=np.float32).reshape(100, 16)
        with pytest.raises(KeyboardInterrupt):
            try:
                copy(0, 100, FakeDeviceArray(rows))
                copy(100, 200, FakeDeviceArray(rows + 1))
                raise KeyboardInterrupt  # the third chunk's computation is interrupted
            finally:
                copy.close()
        assert not binding.stream.queue
        np.testing.assert_array_equal(out[:100], rows)
        np.testing.assert_array_equal(out[100:200], rows + 1)
        assert np.isnan(out[200:]).all()


def test_plain_numpy_out_falls_back_with_one_log_line(caplog, monkeypatch):
    caplog.set_level(logging.WARNING, logger="amf_selector.gpu")
    # Once per process: start from a process that has logged nothing (on a GPU machine the
    # torch tests before this file log the same reason).
    monkeypatch.setattr("amf_selector.gpu.segments._logged_reasons", set())
    rows = np.ones((4, 8), np.float32)
    for _ in range(2):
        out = np.zeros((4, 8), np.float32)
        copy = PinnedCopy(out, binding=FakeBinding())
        copy(0, 4, FakeDeviceArray(rows))
        copy.close()
        assert copy.mode == "plain" and "private process memory" in copy.fallback_reason
        np.testing.assert_array_equal(out, rows)
    logged = [r for r in caplog.records if "private process memory" in r.getMessage()]
    assert len(logged) == 1, "the reason is logged once per process"


def test_a_driver_that_refuses_gives_the_plain_copy_and_its_message(client, caplog):
    caplog.set_level(logging.WARNING, logger="amf_selector.gpu")
    binding = FakeBinding(CountingRegistrar(refuse="operation not permitted (cudaError 800)"))
    segments = PinnedSegments(unmap_hook=False)
    with small_loan(client, 64, 8) as req:
        copy = PinnedCopy(req.targets, segments=segments, binding=binding)
        rows = np.random.default_rng(0).standard_normal((64, 8)).astype(np.float32)
        copy(0, 64, FakeDeviceArray(rows))
        copy.close()
        assert copy.mode == "plain" and "operation not permitted" in copy.fallback_reason
        np.testing.assert_array_equal(req.targets, rows)
    assert any("operation not permitted" in r.getMessage() for r in caplog.records)
    assert binding.pieces == []
    segments.close()


def test_without_cupy_or_torch_a_cuda_array_is_copied_plainly_saying_so(caplog, monkeypatch):
    caplog.set_level(logging.WARNING, logger="amf_selector.gpu")
    monkeypatch.setitem(__import__("sys").modules, "cupy", None)  # import cupy -> ImportError
    monkeypatch.setitem(__import__("sys").modules, "torch", None)
    monkeypatch.setattr("amf_selector.gpu.bindings._failed", {})
    monkeypatch.setattr("amf_selector.gpu.bindings._made", {})
    out = np.zeros((3, 2), np.float32)
    rows = np.arange(6, dtype=np.float32).reshape(3, 2)
    copy = PinnedCopy(out)
    copy(0, 3, FakeDeviceArray(rows))
    copy.close()
    assert copy.mode == "plain"
    assert "cupy is not installed" in copy.fallback_reason
    assert "torch is not installed" in copy.fallback_reason
    np.testing.assert_array_equal(out, rows)
    assert any("install CuPy" in r.getMessage() for r in caplog.records)


def test_rows_on_the_cpu_are_copied_plainly_without_a_log_line(caplog):
    caplog.set_level(logging.WARNING, logger="amf_selector.gpu")
    out = np.zeros((3, 2), np.float32)
    copy = PinnedCopy(out)
    # A padded chunk of a JAX array on the CPU (explicitly: on a GPU machine JAX's default
    # device is the GPU).
    copy(0, 3, jax.device_put(jnp.ones((4, 2)), jax.devices("cpu")[0]))
    copy.close()
    assert copy.mode == "plain" and "not on a CUDA device" in copy.fallback_reason
    np.testing.assert_array_equal(out, np.ones((3, 2)))
    assert caplog.records == []


def test_bad_chunk_shapes_are_refused():
    copy = PinnedCopy(np.zeros((4, 3), np.float32), binding=FakeBinding())
    with pytest.raises(ValueError, match="has 3 columns but the embedding has 5"):
        copy.prepare(5)
    with pytest.raises(ValueError, match=r"cannot fill rows \[0, 4\)"):
        copy(0, 4, FakeDeviceArray(np.zeros((2, 3), np.float32)))
    with pytest.raises(ValueError, match="outside out"):
        copy(2, 6, FakeDeviceArray(np.zeros((4, 3), np.float32)))
    with pytest.raises(ValueError, match="float32, C-contiguous and writable"):
        PinnedCopy(np.zeros((4, 3), np.float64))


# ----------------------------------------------------------------------------------------------
# The JAX producer


def _features(params, obs):
    return jnp.tanh(obs @ params["w"])


def _jax_problem(n=300, obs_dim=5, hidden=16, actions=3):
    key = jax.random.key(0)
    params = {
        "w": jax.random.normal(key, (obs_dim, hidden)),
        "head": init_dense_gaussian_head(jax.random.fold_in(key, 1), hidden, actions),
    }
    obs = np.asarray(jax.random.normal(jax.random.fold_in(key, 2), (n, obs_dim)))
    return params, obs


@pytest.fixture
def fake_cuda(monkeypatch, tiny_cells):
    """Make the JAX path take the asynchronous copy through a fake binding."""
    binding = FakeBinding()
    monkeypatch.setattr(pinned_copy, "is_cuda_array", lambda rows: True)
    monkeypatch.setattr(pinned_copy, "binding_for", lambda rows, prefer=None: binding)
    monkeypatch.setattr(pinned_copy, "pinned_segments", lambda: tiny_cells)
    return binding


def test_jax_write_embeddings_through_the_async_path_equals_the_plain_path(client, fake_cuda):
    params, obs = _jax_problem()
    embedder = Embedder(_features, chunk_rows=64)  # 300 rows: 5 chunks, the last padded
    d = embedder.dim(params, (obs.shape[1],))
    plain = np.full((obs.shape[0], d), POISON, np.float32)
    embedder.write(params, obs, plain, pinned=False)
    with small_loan(client, obs.shape[0], d) as req:
        req.targets.fill(POISON)
        embedder.write(params, obs, req.targets)
        np.testing.assert_array_equal(req.targets, plain)
    np.testing.assert_array_equal(plain, np.asarray(embedder(params, obs)))
    assert fake_cuda.producer_waits == 5 and fake_cuda.uncovered == []
    assert fake_cuda.max_chunks_in_flight == 1 and not fake_cuda.stream.queue


def test_jax_write_embeddings_waits_for_its_copies_when_a_chunk_fails(client, fake_cuda):
    params, obs = _jax_problem()
    embedder = Embedder(_features, chunk_rows=64)
    d = embedder.dim(params, (obs.shape[1],))
    calls = []

    def failing(*args):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return embedder._jitted(*args)

    from amf_selector.jax.embeddings import write_embeddings

    with small_loan(client, obs.shape[0], d) as req:
        req.targets.fill(POISON)
        with pytest.raises(KeyboardInterrupt):
            write_embeddings(failing, params, obs, req.targets, chunk_rows=64)
        assert not fake_cuda.stream.queue  # nothing left in flight into the loan
        want = np.asarray(embedder(params, obs))
        np.testing.assert_array_equal(req.targets[:128], want[:128])  # chunks 1-2 copied
        assert np.isnan(req.targets[192:]).all()
