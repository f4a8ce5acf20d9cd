"""Real CUDA registration of real loans and real asynchronous copies (skipped without a GPU).

Against the plain copy's bytes: every loan is poisoned with NaN first, and the rows come from
random inputs, so an unwritten or misplaced element shows. Run on the device machine (see
python/amf_selector/gpu/README.md for the command).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from gpu_fakes import SharedFile, small_loan

import amf_selector
from amf_selector.gpu import PinnedCopy, PinnedSegments, TorchBinding, pinned_segments
from amf_selector.gpu.bindings import TorchRegistrar
from amf_selector.torch import Embedder, HostCopy
from policies import Interrupting, gaussian_mlp

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

POISON = float("nan")


class CountedTorchRegistrar(TorchRegistrar):
    """The real registrar, counting the calls CUDA accepted."""

    def __init__(self) -> None:
        super().__init__()
        self.registered: list[int] = []
        self.unregistered: list[int] = []

    def register(self, ptr: int, nbytes: int) -> None:
        """Register and count."""
        super().register(ptr, nbytes)
        self.registered.append(ptr)

    def unregister(self, ptr: int) -> None:
        """Unregister and count."""
        super().unregister(ptr)
        self.unregistered.append(ptr)


class CountedBinding(TorchBinding):
    """torch's binding with the counted registrar."""

    def __init__(self) -> None:
        super().__init__()
        self.registrar = CountedTorchRegistrar()


def _embedder(chunk_rows=1000, **kw):
    policy = gaussian_mlp(seed=3, obs=6, hidden=64, **kw).cuda()
    return Embedder(policy, "4", chunk_rows=chunk_rows)


def test_a_registered_loan_gets_the_plain_copys_bytes_and_is_unregistered_on_close(selector):
    segments = PinnedSegments()
    binding = CountedBinding()
    embedder = _embedder()
    obs = torch.randn(5000, 6, device="cuda")
    want = embedder(obs).cpu().numpy()  # one blocking copy of the gathered tensor
    d = embedder.dim()
    try:
        client = amf_selector.Client(selector, max_request_bytes=64 << 20)
        with small_loan(client, 5000, d) as req:
            req.targets.fill(POISON)
            copy = PinnedCopy(req.targets, segments=segments, binding=binding)
            embedder.write(obs, out=req.targets, copy=copy)
            assert copy.mode == "pinned", copy.fallback_reason
            np.testing.assert_array_equal(req.targets, want)
            assert torch.from_numpy(req.targets).is_pinned()  # CUDA sees page-locked memory
        first = len(binding.registrar.registered)
        assert first >= 1
        for _ in range(3):  # the next requests land in the registered segment
            obs = torch.randn(5000, 6, device="cuda")
            with small_loan(client, 5000, d) as req:
                req.targets.fill(POISON)
                copy = PinnedCopy(req.targets, segments=segments, binding=binding)
                embedder.write(obs, out=req.targets, copy=copy)
                np.testing.assert_array_equal(req.targets, embedder(obs).cpu().numpy())
        assert len(binding.registrar.registered) <= first + 1, "registered per request"
        client.close()  # the unmap hook unregisters before the segment goes
        assert sorted(binding.registrar.unregistered) == sorted(binding.registrar.registered)
        assert segments.mappings == []
    finally:
        segments.close()


def test_the_default_copy_of_a_cuda_embedder_is_the_registered_one(client):
    embedder = _embedder(chunk_rows=512)
    obs = torch.randn(3000, 6, device="cuda")
    want = embedder(obs).cpu().numpy()
    with small_loan(client, 3000, embedder.dim()) as req:
        req.targets.fill(POISON)
        embedder.write(obs, out=req.targets)  # default_copy -> PinnedCopy
        np.testing.assert_array_equal(req.targets, want)
        assert torch.from_numpy(req.targets).is_pinned()


def test_a_plain_copy_into_a_partly_registered_loan_is_cut_at_its_cells(selector):
    # On an H200 one torch copy_ from the GPU into a loan whose segment was registered only in
    # part failed with "invalid argument"; HostCopy (and PinnedCopy's plain fallback) now cut
    # such a copy at the registered cells.
    segments = pinned_segments()
    src = torch.randn(20_000, 512, device="cuda")  # 41 MB: three cells of 16 MiB
    want = src.cpu().numpy()
    with amf_selector.Client(selector, max_request_bytes=64 << 20) as client:
        with small_loan(client, 20_000, 512) as req:
            view = req.targets
            view.fill(POISON)
            segments.pin(view[:10], TorchBinding().registrar)  # the first cell only
            assert segments.splits(view)
            HostCopy(view)(0, view.shape[0], src)
            np.testing.assert_array_equal(view, want)
    assert segments.pinned_bytes == 0  # the client's close unregistered the cell


def test_a_plain_numpy_out_on_cuda_falls_back_with_the_same_bytes(caplog):
    caplog.set_level(logging.WARNING, logger="amf_selector.gpu")
    embedder = _embedder(chunk_rows=700)
    obs = torch.randn(2000, 6, device="cuda")
    out = np.full((2000, embedder.dim()), POISON, np.float32)
    copy = PinnedCopy(out)
    embedder.write(obs, out=out, copy=copy)
    assert copy.mode == "plain" and "private process memory" in copy.fallback_reason
    np.testing.assert_array_equal(out, embedder(obs).cpu().numpy())
    assert any("private process memory" in r.getMessage() for r in caplog.records)
    assert not torch.from_numpy(out).is_pinned()


def test_an_interrupted_write_leaves_no_copy_in_flight(client):
    model = Interrupting(gaussian_mlp(seed=4, obs=6, hidden=64).cuda(), at_call=3)
    embedder = Embedder(model, "policy.4", chunk_rows=1000)
    obs = torch.randn(4000, 6, device="cuda")
    with small_loan(client, 4000, embedder.dim()) as req:
        req.targets.fill(POISON)
        copy = PinnedCopy(req.targets)
        with pytest.raises(KeyboardInterrupt):
            embedder.write(obs, out=req.targets, copy=copy)
        assert copy.mode == "pinned"
        assert copy._stream.query(), "a copy into the loan is still running after the write"
        model.at_call = 0
        want = embedder(obs).cpu().numpy()
        np.testing.assert_array_equal(req.targets[:2000], want[:2000])
        assert np.isnan(req.targets[2000:]).all()


def test_the_cupy_binding_copies_torch_rows_too(client):
    pytest.importorskip("cupy")
    embedder = _embedder(chunk_rows=800)
    obs = torch.randn(3000, 6, device="cuda")
    want = embedder(obs).cpu().numpy()
    with small_loan(client, 3000, embedder.dim()) as req:
        req.targets.fill(POISON)
        copy = PinnedCopy(req.targets, binding="cupy")
        embedder.write(obs, out=req.targets, copy=copy)
        assert copy.mode == "pinned", copy.fallback_reason
        np.testing.assert_array_equal(req.targets, want)


def test_a_segment_replaced_at_the_same_addresses_gets_the_copies_not_the_old_pages(caplog):
    """iceoryx2 may drop a segment and map a new one where it was: the copy must reach the new."""
    caplog.set_level(logging.WARNING, logger="amf_selector.gpu")
    segments = PinnedSegments(unmap_hook=False)
    binding = CountedBinding()
    rows = torch.randn(2048, 1024, device="cuda")
    try:
        for round_ in range(3):
            shm = SharedFile(8 << 20, width=1024)
            copy = None
            try:
                shm.view.fill(POISON)
                copy = PinnedCopy(shm.view, segments=segments, binding=binding)
                copy(0, 2048, rows + round_)
                copy.close()
                assert copy.mode == "pinned", copy.fallback_reason
                np.testing.assert_array_equal(shm.view, (rows + round_).cpu().numpy())
            finally:
                del copy  # it holds a view of the mapping, which cannot close while exported
                shm.close()  # unmapped behind the registry's back
        # each round's stale registration was dropped before the next registered its own
        assert len(binding.registrar.registered) == 3
        assert segments.unregistered == 2 and len(segments.mappings) == 1
        refused = [r.getMessage() for r in caplog.records if "Unregister" in r.getMessage()]
        print(
            f"cudaHostUnregister after munmap: {len(binding.registrar.unregistered)} of 2 "
            f"accepted; refusals logged: {refused}"
        )
    finally:
        segments.close()
