"""The JAX producer's copy into a registered loan on a GPU: CuPy and torch (skipped elsewhere).

``write_embeddings`` hands each chunk by DLPack to CuPy (preferred) or torch, whose asynchronous
copy writes it into the CUDA-registered loan; the bytes must equal the plain ``np.asarray``
path's. Needs jax with a CUDA backend in the torch environment (the device machine has both).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

jax = pytest.importorskip("jax")

import jax.numpy as jnp  # noqa: E402

from amf_selector.gpu import bindings, pinned_copy  # noqa: E402
from amf_selector.jax import Embedder  # noqa: E402
from amf_selector.jax.embeddings import init_dense_gaussian_head  # noqa: E402

pytestmark = pytest.mark.skipif(
    jax.default_backend() != "gpu", reason="needs JAX with a CUDA backend"
)

POISON = np.float32(np.nan)


def _problem(n=5000, obs_dim=16, hidden=128, actions=4):
    key = jax.random.key(7)
    params = {
        "w": jax.random.normal(key, (obs_dim, hidden)) / 4,
        "head": init_dense_gaussian_head(jax.random.fold_in(key, 1), hidden, actions),
    }
    obs = jax.random.normal(jax.random.fold_in(key, 2), (n, obs_dim))
    return params, obs


def _features(params, obs):
    return jnp.tanh(obs @ params["w"])


@pytest.mark.parametrize("prefer", ["cupy", "torch"])
def test_jax_chunks_reach_the_registered_loan_byte_for_byte(client, monkeypatch, prefer):
    if prefer == "cupy":
        pytest.importorskip("cupy")
    used = []

    def binding_for(rows, _prefer=None):
        binding = bindings.binding_for(rows, prefer)
        used.append(binding.name)
        return binding

    monkeypatch.setattr(pinned_copy, "binding_for", binding_for)
    params, obs = _problem()
    embedder = Embedder(_features, chunk_rows=1024)  # 5 chunks, the last one padded
    d = embedder.dim(params, (obs.shape[1],))
    plain = np.full((obs.shape[0], d), POISON, np.float32)
    embedder.write(params, obs, plain, pinned=False)
    np.testing.assert_array_equal(plain, np.asarray(embedder(params, obs)))
    with client.loan(n_targets=obs.shape[0], n_candidates=8, dim=d, n_blocks=2, n_tasks=2) as req:
        req.targets.fill(POISON)
        embedder.write(params, obs, req.targets)
        assert used == [prefer]
        assert torch.from_numpy(req.targets).is_pinned()
        np.testing.assert_array_equal(req.targets, plain)
