"""Embedder.write through PinnedCopy on a CPU: same bytes as the plain path, every exit path.

A fake binding (tests/python/gpu_fakes.py) stands in for the CUDA runtime and does each copy
only when the copy step waits for it; the loans, the selector and the client's close are real.
The real registration and copies run in tests/torch/test_gpu_copy.py on a GPU.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from gpu_fakes import CountingRegistrar, FakeBinding, FakeDeviceArray, small_loan

import amf_selector
from amf_selector.gpu import PinnedCopy, PinnedSegments, RegistrationRefused
from amf_selector.gpu.bindings import TorchRegistrar
from amf_selector.torch import Embedder, HostCopy, NonFiniteEmbeddingError, default_copy
from policies import Interrupting, gaussian_mlp

POISON = float("nan")


@pytest.fixture
def page_cells():
    segments = PinnedSegments(cell_bytes=4096, unmap_hook=False)
    yield segments
    segments.close()


def test_default_copy_is_plain_on_the_cpu_and_pinned_on_cuda():
    out = np.zeros((2, 3), np.float32)
    assert isinstance(default_copy(out, torch.device("cpu")), HostCopy)
    assert isinstance(default_copy(out, torch.device("cuda", 0)), PinnedCopy)


@pytest.mark.parametrize("chunk_rows", [7, 64, 1000])
def test_chunked_async_write_equals_the_plain_write(client, page_cells, chunk_rows):
    policy = gaussian_mlp(seed=1)
    embedder = Embedder(policy, "4", chunk_rows=chunk_rows)
    obs = torch.randn(333, 6)
    d = embedder.dim()
    plain = np.full((333, d), POISON, np.float32)
    embedder.write(obs, out=plain)  # HostCopy
    binding = FakeBinding()
    with small_loan(client, 333, d) as req:
        req.targets.fill(POISON)
        copy = PinnedCopy(req.targets, segments=page_cells, binding=binding)
        embedder.write(obs, out=req.targets, copy=copy)
        assert copy.mode == "pinned"
        np.testing.assert_array_equal(req.targets, plain)
    np.testing.assert_array_equal(plain, embedder(obs).numpy())
    assert binding.uncovered == [] and binding.max_chunks_in_flight == 1
    assert binding.producer_waits == -(-333 // chunk_rows) and not binding.stream.queue


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError, NonFiniteEmbeddingError])
def test_every_exit_path_of_a_write_leaves_no_copy_in_flight_and_keeps_serving(selector, error):
    registrar = CountingRegistrar()
    segments = PinnedSegments(cell_bytes=4096)  # released by the client's close (unmap hook)
    model = Interrupting(gaussian_mlp(seed=2), at_call=3, error=error)
    embedder = Embedder(model, "policy.4", chunk_rows=50)
    obs = torch.randn(200, 6)
    d = embedder.dim()
    try:
        client = amf_selector.Client(selector)
        with small_loan(client, 200, d) as req:
            req.targets.fill(POISON)
            binding = FakeBinding(registrar)
            with pytest.raises(error):
                embedder.write(
                    obs,
                    out=req.targets,
                    copy=PinnedCopy(req.targets, segments=segments, binding=binding),
                )
            assert not binding.stream.queue, "a copy into the loan outlived the write"
            model.at_call = 0
            want = embedder(obs).numpy()
            np.testing.assert_array_equal(req.targets[:100], want[:100])  # chunks 1-2
            assert np.isnan(req.targets[100:]).all()
            assert registrar.live  # the segment stays registered for the next request
            embedder.write(
                obs,
                out=req.targets,
                copy=PinnedCopy(req.targets, segments=segments, binding=binding),
            )
            np.testing.assert_array_equal(req.targets, want)
            embedder.write(obs[:8], out=req.candidates)  # plain: a loan of several sections
            req.candidate_block[:] = [0, 0, 0, 0, 1, 1, 1, 1]
            req.block_task[:] = [0, 1]
            ranking = req.send(objective="amf")  # the loan is still good to send
            assert sorted(ranking.tasks.tolist()) == [0, 1]
        client.close()
        assert registrar.live == {} and registrar.unregisters == registrar.registers
    finally:
        segments.close()


def test_torch_without_a_gpu_falls_back_saying_why(caplog, monkeypatch):
    caplog.set_level(logging.WARNING, logger="amf_selector.gpu")
    monkeypatch.setattr("amf_selector.gpu.bindings._failed", {})
    monkeypatch.setattr("amf_selector.gpu.bindings._made", {})
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = np.zeros((3, 2), np.float32)
    rows = np.arange(6, dtype=np.float32).reshape(3, 2)
    copy = PinnedCopy(out, binding="torch")
    copy(0, 3, FakeDeviceArray(rows))
    copy.close()
    assert copy.mode == "plain" and "sees no CUDA device" in copy.fallback_reason
    np.testing.assert_array_equal(out, rows)
    assert any("sees no CUDA device" in r.getMessage() for r in caplog.records)


class _RefusingCudart:
    """torch 2.11's ``cudart()`` surface (no ``cudaGetLastError``), refusing every call."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def cudaHostRegister(self, ptr: int, nbytes: int, flags: int) -> int:  # noqa: N802
        self.calls.append("register")
        return 712  # cudaErrorHostMemoryAlreadyRegistered

    def cudaHostUnregister(self, ptr: int) -> int:  # noqa: N802
        self.calls.append("unregister")
        return 713  # cudaErrorHostMemoryNotRegistered

    def cudaGetErrorString(self, err: int) -> str:  # noqa: N802
        return f"error {err}"


def test_a_torch_refusal_is_a_registration_refused_even_without_cuda_get_last_error():
    registrar = object.__new__(TorchRegistrar)  # no CUDA here: skip torch.cuda.cudart()
    registrar._cudart = _RefusingCudart()
    registrar._cuda_major = "13"
    with pytest.raises(RegistrationRefused, match=r"cudaHostRegister: error 712 \(cudaError 712\)"):
        registrar.register(4096, 4096)
    with pytest.raises(RegistrationRefused, match="cudaHostUnregister: error 713"):
        registrar.unregister(4096)
    assert registrar._cudart.calls == ["register", "unregister"]
