"""JAX embeddings beyond the last layer, and their CountSketch, against independent references.

* ``params="all"`` and leaf paths equal per-sample :func:`jax.grad` of the Gaussian NLL (or its
  Fisher surrogate) written out here, for every label, including a hand-built low-rank
  adapter chosen by name;
* the sketch is exactly :func:`amf_selector.countsketch.countsketch` (numpy, and so the torch
  embedder's map) of the exact rows, for any chunking and memory bound;
* the memory bound holds in XLA's own accounting of the compiled function's temporaries;
* the space is recorded and bad arguments are refused.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

jax = pytest.importorskip("jax")
jnp = jax.numpy

from amf_selector.countsketch import countsketch  # noqa: E402
from amf_selector.jax import LABELS, Embedder, dense_gaussian_head, gaussian_nll  # noqa: E402
from amf_selector.jax.policy import init_mlp_policy, mlp_features  # noqa: E402

N, OBS, A = 11, 5, 2
SQRT2 = math.sqrt(2.0)


def _params() -> dict:
    params = init_mlp_policy(jax.random.key(0), OBS, A, (12, 8))
    params["head"]["mean"]["kernel"] = 0.5 * jax.random.normal(jax.random.key(1), (8, A))
    params["head"]["log_std"]["bias"] = jnp.array([-0.6, 0.3])
    return params


def _batch():
    obs = jax.random.normal(jax.random.key(3), (N, OBS))
    actions = jax.random.normal(jax.random.key(4), (N, A))
    return obs, actions


def _reference(params, obs, label, actions, key, chosen) -> np.ndarray:
    """One jax.grad per row of the loss written from its formula, w.r.t. ``chosen(path)``."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    paths = ["/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in p) for p, _ in flat]
    leaves = [leaf for _, leaf in flat]
    idx = [i for i, p in enumerate(paths) if chosen(p)]

    def row_loss(sel, o, i):
        full = list(leaves)
        for j, leaf in zip(idx, sel, strict=True):
            full[j] = leaf
        p = jax.tree_util.tree_unflatten(treedef, full)
        h = mlp_features(p, o)
        mean, log_std = dense_gaussian_head(p["head"], h)
        if label == "expected":
            return jnp.sum(mean * jax.lax.stop_gradient(jnp.exp(-log_std)) + SQRT2 * log_std)
        if label == "sampled":
            eps = jax.random.normal(jax.random.fold_in(key, i), (A,))
            a = jax.lax.stop_gradient(mean + jnp.exp(log_std) * eps)
        else:
            a = actions[i]
        return gaussian_nll(mean, log_std, a)

    rows = []
    for i in range(obs.shape[0]):
        g = jax.grad(row_loss)([leaves[j] for j in idx], obs[i], i)
        rows.append(np.concatenate([np.ravel(x) for x in g]))
    return np.stack(rows).astype(np.float64)


def _call(embedder, params, obs, label, actions, key):
    kw = {"actions": actions} if label == "demo" else {}
    if label == "sampled":
        kw["key"] = key
    return np.asarray(embedder(params, obs, **kw), np.float64)


@pytest.mark.parametrize("label", LABELS)
@pytest.mark.parametrize("params_choice", ["all", ("torso/1", "head/mean")])
def test_deep_embeddings_equal_per_sample_grad(label, params_choice):
    params, (obs, actions), key = _params(), _batch(), jax.random.key(9)
    embedder = Embedder(mlp_features, label=label, params=params_choice, chunk_rows=4)
    got = _call(embedder, params, obs, label, actions, key)
    if params_choice == "all":
        chosen = lambda p: True  # noqa: E731
    else:
        chosen = lambda p: p.startswith(("torso/1/", "head/mean/"))  # noqa: E731
    ref = _reference(params, obs, label, actions, key, chosen)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=2e-5 * np.abs(ref).max())


def test_a_hand_built_low_rank_adapter_chosen_by_name():
    base = _params()
    lora = {
        "down": 0.3 * jax.random.normal(jax.random.key(5), (8, 2)),
        "up": 0.3 * jax.random.normal(jax.random.key(6), (2, A)),
    }
    params = {**base, "lora": lora}

    def features(p, o):
        return mlp_features(p, o)

    def head(head_params, h):  # the adapter adds h @ down @ up to the mean
        dense, adapter = head_params
        mean, log_std = dense_gaussian_head(dense, h)
        return mean + h @ adapter["down"] @ adapter["up"], log_std

    embedder = Embedder(
        features,
        head_params=lambda p: (p["head"], p["lora"]),
        head=head,
        params=["lora"],
        label="demo",
    )
    obs, actions = _batch()
    got = np.asarray(embedder(params, obs, actions=actions), np.float64)
    assert embedder.space(params).n_parameters == 8 * 2 + 2 * A

    def row_loss(ad, o, a):
        h = mlp_features(base, o)
        mean, log_std = dense_gaussian_head(base["head"], h)
        return gaussian_nll(mean + h @ ad["down"] @ ad["up"], log_std, a)

    ref = np.stack(
        [
            np.concatenate(
                [np.ravel(g) for g in jax.tree_util.tree_leaves(jax.grad(row_loss)(lora, o, a))]
            )
            for o, a in zip(obs, actions, strict=True)
        ]
    )
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=2e-5 * np.abs(ref).max())


@pytest.mark.parametrize("params_choice", ["last", "all"])
def test_sketch_is_the_countsketch_of_the_exact_rows(params_choice):
    params, (obs, _) = _params(), _batch()
    exact = np.asarray(Embedder(mlp_features, params=params_choice)(params, obs), np.float64)
    d = exact.shape[1]
    for k, seed in ((8, 0), (64, 2**33 + 1)):
        embedder = Embedder(
            mlp_features,
            params=params_choice,
            sketch=k,
            sketch_seed=seed,
            chunk_rows=4,
            max_grad_bytes=4 * d * 3,  # 3 rows at a time: several micro-chunks per chunk
        )
        got = np.asarray(embedder(params, obs), np.float64)
        np.testing.assert_allclose(got, countsketch(exact, k, seed), rtol=1e-5, atol=1e-5)
        out = np.zeros((N, k), np.float32)
        embedder.write(params, np.asarray(obs), out)
        np.testing.assert_allclose(out, got, rtol=1e-6, atol=1e-6)
        space = embedder.space(params)
        assert (space.sketch, space.k, space.seed, space.dim, space.n_parameters) == (
            "countsketch",
            k,
            seed,
            k,
            d,
        )
        assert embedder.dim(params, (OBS,)) == k


def test_memory_bound_in_xlas_accounting():
    params = init_mlp_policy(jax.random.key(0), OBS, A, (64, 64))
    obs = jnp.zeros((256, OBS))
    d = sum(np.size(x) for x in jax.tree_util.tree_leaves(params))
    full = 4 * 256 * d  # every row's gradient at once: about 4.6 MB

    def temp_bytes(embedder) -> int:
        lowered = jax.jit(embedder._embed).lower(params, obs, None, None, 0)
        return int(lowered.compile().memory_analysis().temp_size_in_bytes)

    bound = 8 * 4 * d  # 8 rows at a time
    bounded = temp_bytes(Embedder(mlp_features, params="all", sketch=64, max_grad_bytes=bound))
    unbounded = temp_bytes(Embedder(mlp_features, params="all", sketch=64))
    assert unbounded >= full, f"the unbounded plan holds {unbounded:,} bytes (< {full:,})"
    # The micro-chunk's gradients, their signed copy, the sketched rows (256 x 64) and change;
    # measured 343 kB against 9.6 MB unbounded (jax 0.12.1, CPU).
    assert bounded <= 3 * bound + 256 * 64 * 4, f"bounded temporaries {bounded:,} bytes"


def test_bad_arguments_are_refused():
    params, (obs, _) = _params(), _batch()
    with pytest.raises(ValueError, match="no requires_grad: name the leaves"):
        Embedder(mlp_features, params="trainable")
    with pytest.raises(ValueError, match="'torso/7', which is no leaf path"):
        Embedder(mlp_features, params=["torso/7"])(params, obs)
    with pytest.raises(ValueError, match="embedding='features' differentiates none"):
        Embedder(mlp_features, embedding="features", sketch=4)
    with pytest.raises(ValueError, match="less than one row's gradient"):
        Embedder(mlp_features, params="all", max_grad_bytes=16)(params, obs)
    with pytest.raises(ValueError, match=r"sketch \(the width k\) must be in"):
        Embedder(mlp_features, sketch=-3)
