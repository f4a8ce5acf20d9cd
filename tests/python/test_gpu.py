"""Where the selector computes, as its answers report it, and the GPU backend through the service.

The first test runs everywhere: a selector with the default configuration computes on the CPU
and says so. The others need an NVIDIA GPU and the CUDA libraries (``scripts/gpu_test.sh``
sets ``AMF_EXPECT_CUDA=1`` on such a machine): a selector with ``engine.device = "cuda"``
answers the agreement cases within the reference's tolerance, from the GPU.
"""

from __future__ import annotations

import os

import pytest

import amf_selector
from conftest import Selector, unique_instance
from helpers import assert_agrees
from test_agreement import N_CASES, case_request, describe

needs_gpu = pytest.mark.skipif(
    not os.environ.get("AMF_EXPECT_CUDA"),
    reason="needs an NVIDIA GPU (scripts/gpu_test.sh sets AMF_EXPECT_CUDA=1 there)",
)


def test_a_default_selector_computes_on_the_cpu_and_says_so(client):
    request, _ = case_request(0)
    got = client.rank(**request)
    assert (got.device, got.device_fallback) == ("cpu", "none")
    assert got.cross_precision in ("f32", "f64", "none")
    assert amf_selector.Ranking.from_dict(got.to_dict()).device == "cpu"


@pytest.fixture(scope="module", params=["f32", "tf32"])
def gpu_selector(request, tmp_path_factory):
    config = f'[engine]\ndevice = "cuda"\ngpu_precision = "{request.param}"\n'
    selector = Selector(
        unique_instance(f"gpu-{request.param}"), tmp_path_factory.mktemp("gpu"), config=config
    )
    yield request.param, selector
    selector.stop()


@needs_gpu
def test_a_cuda_selector_agrees_with_the_reference(gpu_selector):
    precision, selector = gpu_selector
    on_gpu = 0
    with amf_selector.Client(selector.instance, timeout=60.0) as client:
        for i in range(N_CASES):
            request, ref = case_request(i)
            got = client.rank(**request)
            where = f"{precision} case {i}: {describe(request)}"
            if request["objective"] in ("amf", "uncertainty"):
                assert got.device == "cuda", f"{where}: fallback {got.device_fallback}"
            if got.device == "cuda":
                on_gpu += 1
                if got.cross_precision == "tf32":
                    # TF32 products: scores within 1e-2 (the Rust suite's TF32 tolerance) of
                    # the reference or of its top score.
                    expected = dict(ref.ranking)
                    top = max((abs(s) for s in expected.values()), default=0.0)
                    assert sorted(got.tasks.tolist()) == sorted(expected), where
                    for task, score in got.ranking:
                        want = expected[task]
                        assert abs(score - want) <= 1e-2 * max(abs(want), 1e-2 * top) + 1e-9, (
                            f"{where}: task {task} {score} vs {want}"
                        )
                    continue
            assert_agrees(got, ref, where=where)
    assert on_gpu >= N_CASES // 2
