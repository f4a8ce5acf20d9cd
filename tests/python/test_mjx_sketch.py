"""The agreement measure of the MJX sketch comparison against scipy's Kendall tau-b."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jax")
stats = pytest.importorskip("scipy.stats")

from amf_selector.demo.mjx_sketch import kendall_tau, variants  # noqa: E402


@pytest.mark.parametrize("seed", range(5))
def test_kendall_tau_is_scipys_tau_b_with_ties(seed):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 4, size=9).astype(float)  # ties on purpose
    b = a + rng.integers(-2, 3, size=9)
    assert kendall_tau(a, b) == pytest.approx(stats.kendalltau(a, b).statistic, abs=1e-12)
    assert kendall_tau(a, a) == pytest.approx(1.0)
    assert kendall_tau(a, -a) == pytest.approx(-1.0)


def test_constant_scores_have_no_tau_and_every_arm_is_listed():
    assert np.isnan(kendall_tau(np.ones(5), np.arange(5.0)))
    names = [v.name for v in variants([64, 512])]
    assert names == [
        "last",
        "last2",
        "last2-k64",
        "last2-k512",
        "all",
        "all-k64",
        "all-k512",
        "uniform",
    ]
