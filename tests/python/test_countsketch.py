"""The seeded CountSketch (:mod:`amf_selector.countsketch`) and the embedding space record.

* the hash equals an independent pure-Python implementation of its definition (the module
  docstring), also for seeds above 2**32 and coordinates near 2**32;
* buckets are uniform and signs balanced (chi-square / binomial bounds);
* ``countsketch`` equals the dense matrix S built element by element;
* ``<S phi, S psi>`` is unbiased with the stated variance over many seeds, for Gaussian,
  heavy-tailed, sparse and identical rows (adversarial for a sketch);
* :class:`~amf_selector.space.EmbeddingSpace` checks and records.
"""

from __future__ import annotations

import numpy as np
import pytest

from amf_selector import EmbeddingSpace, Ranking, common_space
from amf_selector.countsketch import (
    check_sketch,
    countsketch,
    countsketch_tables,
    countsketch_variance,
)
from amf_selector.result import TaskDiagnostics

M32 = 0xFFFFFFFF


def _h(x: int) -> int:
    """lowbias32, written from its definition with Python ints."""
    x &= M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & M32
    return x ^ (x >> 16)


def _reference_table(k: int, seed: int, j: int) -> tuple[int, int]:
    key = _h(_h(_h(seed & M32) ^ ((seed >> 32) & M32)) ^ 0x2C1B3C6D)
    u = _h(_h(j) ^ key)
    return (u >> 1) % k, 1 - 2 * (u & 1)


@pytest.mark.parametrize("seed", [0, 1, 12345, 2**32 + 7, 2**64 - 1])
@pytest.mark.parametrize("k", [1, 7, 1024, 2**31])
def test_hash_matches_its_definition(k, seed):
    for offset in (0, 1000, 2**32 - 50):
        buckets, signs = countsketch_tables(k, seed, offset, 50)
        assert buckets.dtype == np.int32 and signs.dtype == np.int8
        want = [_reference_table(k, seed, offset + i) for i in range(50)]
        assert buckets.tolist() == [b for b, _ in want]
        assert signs.tolist() == [s for _, s in want]


def test_buckets_are_uniform_and_signs_balanced():
    k, d = 64, 2**16
    for seed in (0, 99):
        buckets, signs = countsketch_tables(k, seed, 0, d)
        counts = np.bincount(buckets, minlength=k)
        chi2 = float(((counts - d / k) ** 2 / (d / k)).sum())
        assert chi2 < 63 + 6 * np.sqrt(2 * 63), f"chi-square {chi2:.1f} with 63 dof"
        assert abs(int(signs.sum())) < 5 * np.sqrt(d)


def test_countsketch_is_the_dense_map():
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(4, 37))
    k, seed, offset = 5, 3, 11
    dense = np.zeros((k, 37))
    for j in range(37):
        b, s = _reference_table(k, seed, offset + j)
        dense[b, j] = s
    np.testing.assert_allclose(countsketch(rows, k, seed, offset), rows @ dense.T, atol=1e-12)
    # A row split into blocks at their offsets sketches to the sum of the blocks' sketches.
    split = countsketch(rows[:, :20], k, seed, offset) + countsketch(
        rows[:, 20:], k, seed, offset + 20
    )
    np.testing.assert_allclose(split, rows @ dense.T, atol=1e-12)


def _rows(kind: str, rng: np.random.Generator, d: int) -> np.ndarray:
    if kind == "gaussian":
        return rng.normal(size=(4, d))
    if kind == "heavy":
        return rng.standard_t(2.5, size=(4, d))
    if kind == "sparse":  # a few large coordinates: the worst case for a CountSketch
        rows = np.zeros((4, d))
        for r in rows:
            r[rng.choice(d, 3, replace=False)] = rng.normal(size=3) * 10
        return rows
    base = rng.normal(size=d)  # identical and near-identical rows
    return np.stack([base, base, base + 0.01 * rng.normal(size=d), -base])


@pytest.mark.parametrize("kind", ["gaussian", "heavy", "sparse", "identical"])
def test_inner_products_are_unbiased_with_the_stated_variance(kind):
    rng = np.random.default_rng(["gaussian", "heavy", "sparse", "identical"].index(kind))
    d, k, seeds = 200, 16, 3000
    rows = _rows(kind, rng, d)
    exact = rows @ rows.T
    var = countsketch_variance(rows, rows, k)
    samples = np.stack([(lambda s: s @ s.T)(countsketch(rows, k, seed)) for seed in range(seeds)])
    se = np.sqrt(var / seeds)
    nonzero = var > 1e-12 * np.max(var)
    z = (samples.mean(0) - exact)[nonzero] / se[nonzero]
    assert np.max(np.abs(z)) < 4.5, f"{kind}: mean off by up to {np.max(np.abs(z)):.2f} s.e."
    np.testing.assert_allclose(samples.mean(0)[~nonzero], exact[~nonzero], atol=1e-9)
    ratio = samples.var(0, ddof=1)[nonzero] / var[nonzero]
    lo, hi = (0.8, 1.25) if kind != "sparse" else (0.6, 1.6)  # few collisions: noisier
    assert lo < float(np.median(ratio)) < hi, f"{kind}: variance ratios {ratio.round(2)}"


def test_variance_formula_is_below_a_gaussian_projections():
    rng = np.random.default_rng(5)
    phi, psi = rng.normal(size=(3, 50)), rng.normal(size=(2, 50))
    gaussian = (np.outer((phi**2).sum(1), (psi**2).sum(1)) + (phi @ psi.T) ** 2) / 8
    v = countsketch_variance(phi, psi, 8)
    assert np.all(v <= gaussian) and np.all(v >= 0)
    one_hot = np.eye(4)[:1]
    assert countsketch_variance(one_hot, one_hot, 8)[0, 0] == 0.0  # a single coordinate: exact


def test_bad_sketch_arguments_name_the_field_and_the_limit():
    with pytest.raises(ValueError, match=r"sketch \(the width k\) must be in \[1, 2\*\*31\]"):
        check_sketch(0, 0)
    with pytest.raises(TypeError, match="sketch must be an int"):
        check_sketch(2.0, 0)
    with pytest.raises(TypeError, match="sketch_seed must be an int"):
        check_sketch(4, None)
    with pytest.raises(ValueError, match=r"sketch_seed must be in \[0, 2\*\*64\)"):
        check_sketch(4, 2**64)
    with pytest.raises(ValueError, match="exceed the limit of 2\\*\\*32"):
        countsketch_tables(4, 0, 2**32 - 1, 2)


def test_embedding_space_is_checked_and_echoed():
    a = EmbeddingSpace("all", 5000, "abc", "countsketch", 256, 3, dim=256)
    b = EmbeddingSpace("all", 5000, "abc", "countsketch", 256, 3, dim=256)
    assert common_space(a, b) is a
    with pytest.raises(ValueError, match="differ in k: 256 .* vs 128"):
        common_space(a, EmbeddingSpace("all", 5000, "abc", "countsketch", 128, 3, dim=128))
    with pytest.raises(ValueError, match="differ in layout"):
        common_space(a, EmbeddingSpace("all", 5000, "abd", "countsketch", 256, 3, dim=256))
    ranking = Ranking(
        tasks=np.array([1, 0], np.uint32),
        scores=np.array([0.5, 0.1]),
        picks=np.array([1], np.uint32),
        diagnostics=TaskDiagnostics(np.zeros(2), np.zeros(2), np.zeros(2, np.uint32)),
        embedding_space=a,
    )
    assert ranking.to_dict()["embedding_space"]["seed"] == 3
    assert Ranking.from_dict(ranking.to_dict()).embedding_space == a
    assert "countsketch k=256 seed=3" in ranking.summary()
