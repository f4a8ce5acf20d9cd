"""Last-layer embeddings of JAX policies: closed form == vmap(grad) == per-sample jax.grad.

Also: the Fisher (``expected``) form's norm is the expected gradient norm, sampled labels do not
depend on chunking, chunked writes fill a loaned shared-memory view that the real selector ranks
exactly like the same arrays sent by copy, and flax linen / nnx models plug in as documented in
``python/amf_selector/jax/README.md``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

jax = pytest.importorskip("jax")
jnp = jax.numpy

from jax.flatten_util import ravel_pytree  # noqa: E402

from amf_selector.jax import (  # noqa: E402
    LABELS,
    Embedder,
    closed_form_embeddings,
    dense_gaussian_head,
    embedding_dim,
    gaussian_nll,
    output_gradient_embeddings,
    vmap_grad_embeddings,
    write_embeddings,
)
from amf_selector.jax.policy import init_mlp_policy, mlp_features  # noqa: E402

N, OBS, A = 13, 6, 3
TOL = {"rtol": 1e-6, "atol": 1e-6}


def _policy(state_dependent_std: bool) -> dict:
    params = init_mlp_policy(
        jax.random.key(0), OBS, A, (16, 8), state_dependent_std=state_dependent_std
    )
    head = params["head"]
    head["mean"]["kernel"] = 0.5 * jax.random.normal(jax.random.key(1), (8, A))
    head["log_std"]["bias"] = jnp.array([-0.7, 0.1, 0.4])
    if state_dependent_std:
        head["log_std"]["kernel"] = 0.3 * jax.random.normal(jax.random.key(2), (8, A))
    return params


@pytest.fixture(scope="module")
def batch() -> tuple[jax.Array, jax.Array]:
    obs = jax.random.normal(jax.random.key(3), (N, OBS))
    actions = jax.random.normal(jax.random.key(4), (N, A))
    return obs, actions


def _per_sample_grads(head: dict, h: jax.Array, labels: jax.Array) -> np.ndarray:
    """Return the reference: one jax.grad of the Gaussian NLL per state, raveled."""

    def loss(p, hi, ai):
        return gaussian_nll(*dense_gaussian_head(p, hi), ai)

    rows = [ravel_pytree(jax.grad(loss)(head, h[i], labels[i]))[0] for i in range(h.shape[0])]
    return np.stack([np.asarray(r) for r in rows])


@pytest.mark.parametrize("state_dependent_std", [False, True], ids=["std-vector", "std-dense"])
@pytest.mark.parametrize("label", LABELS)
def test_closed_form_equals_vmap_grad_equals_per_sample_grad(batch, label, state_dependent_std):
    obs, actions = batch
    params = _policy(state_dependent_std)
    head, h = params["head"], mlp_features(params, obs)
    key = jax.random.key(7)
    closed = closed_form_embeddings(head, h, label=label, actions=actions, key=key)
    generic = vmap_grad_embeddings(
        dense_gaussian_head, head, h, label=label, actions=actions, key=key
    )
    assert closed.shape == (N, embedding_dim(head))
    np.testing.assert_allclose(np.asarray(closed), np.asarray(generic), **TOL)
    if label == "demo":
        labels = actions
    elif label == "sampled":
        # The hallucinated label of row i: mean + sigma * N(0, I) from fold_in(key, i).
        mean, log_std = dense_gaussian_head(head, h)
        eps = jnp.stack([jax.random.normal(jax.random.fold_in(key, i), (A,)) for i in range(N)])
        labels = mean + jnp.exp(log_std) * eps
    else:
        return  # the expected (Fisher) form is not a gradient at one label: see the next test
    np.testing.assert_allclose(np.asarray(closed), _per_sample_grads(head, h, labels), **TOL)


def test_expected_form_is_the_root_mean_square_gradient(batch):
    """||phi_expected||^2 = E_a ||grad NLL(a)||^2 under the policy's own actions (Fisher)."""
    obs, _ = batch
    params = _policy(True)
    head, h = params["head"], mlp_features(params, obs)
    expected = np.asarray(closed_form_embeddings(head, h, label="expected"), np.float64)
    _, log_std = dense_gaussian_head(head, h)
    ones_h = 1.0 + np.sum(np.asarray(h, np.float64) ** 2, axis=1)  # bias + kernel rows
    sigma2 = np.exp(2 * np.asarray(log_std, np.float64))
    exact = ones_h * np.sum(1.0 / sigma2 + 2.0, axis=1)
    np.testing.assert_allclose(np.sum(expected**2, axis=1), exact, rtol=1e-5)
    draws = [
        np.asarray(closed_form_embeddings(head, h, label="sampled", key=jax.random.key(k)))
        for k in range(400)
    ]
    mc = np.mean([np.sum(d.astype(np.float64) ** 2, axis=1) for d in draws], axis=0)
    np.testing.assert_allclose(mc, exact, rtol=0.2)


def test_generic_path_on_a_nonlinear_head_equals_per_sample_grad(batch):
    obs, actions = batch

    def head_fn(p, h):  # a squashed mean and a state-dependent std through a hidden layer
        z = jnp.tanh(h @ p["w1"])
        return jnp.tanh(z @ p["w_mean"]), -1.0 + 0.5 * jnp.sin(z @ p["w_std"])

    keys = jax.random.split(jax.random.key(9), 3)
    head = {
        "w1": jax.random.normal(keys[0], (OBS, 5)),
        "w_mean": jax.random.normal(keys[1], (5, A)),
        "w_std": jax.random.normal(keys[2], (5, A)),
    }
    got = vmap_grad_embeddings(head_fn, head, obs, label="demo", actions=actions)

    def loss(p, hi, ai):
        return gaussian_nll(*head_fn(p, hi), ai)

    want = np.stack(
        [np.asarray(ravel_pytree(jax.grad(loss)(head, obs[i], actions[i]))[0]) for i in range(N)]
    )
    np.testing.assert_allclose(np.asarray(got), want, **TOL)
    # expected: the vjp with the Fisher coefficients (1/sigma, sqrt 2) of every output.
    mean, log_std = jax.vmap(head_fn, in_axes=(None, 0))(head, obs)
    exp = vmap_grad_embeddings(head_fn, head, obs, label="expected")
    i = 4
    _, vjp = jax.vjp(lambda p: head_fn(p, obs[i]), head)
    ref = ravel_pytree(vjp((jnp.exp(-log_std[i]), jnp.full(A, math.sqrt(2.0))))[0])[0]
    np.testing.assert_allclose(np.asarray(exp[i]), np.asarray(ref), **TOL)
    assert np.all(np.isfinite(np.asarray(mean)))


def test_embedder_kinds_and_methods_agree(batch):
    obs, actions = batch
    params = _policy(False)
    closed = Embedder(mlp_features, label="demo", method="closed_form")
    generic = Embedder(mlp_features, label="demo", method="vmap_grad")
    np.testing.assert_allclose(
        np.asarray(closed(params, obs, actions=actions)),
        np.asarray(generic(params, obs, actions=actions)),
        **TOL,
    )
    assert closed.dim(params, (OBS,)) == embedding_dim(params["head"]) == 2 * A + 8 * A
    feats = Embedder(mlp_features, embedding="features")
    np.testing.assert_allclose(
        np.asarray(feats(params, obs)), np.asarray(mlp_features(params, obs)), **TOL
    )
    out_grad = Embedder(mlp_features, embedding="output_gradient", label="demo")
    got = np.asarray(out_grad(params, obs, actions=actions))
    mean, log_std = dense_gaussian_head(params["head"], mlp_features(params, obs))
    z = (actions - mean) * jnp.exp(-log_std)
    want = np.concatenate([-z * jnp.exp(-log_std), 1 - z * z], axis=1)
    np.testing.assert_allclose(got, want, **TOL)
    assert got.shape == (N, 2 * A)
    direct = output_gradient_embeddings(
        dense_gaussian_head,
        params["head"],
        mlp_features(params, obs),
        label="demo",
        actions=actions,
    )
    np.testing.assert_allclose(got, np.asarray(direct), **TOL)


def test_chunked_write_matches_one_shot_and_sampled_is_chunk_independent(batch):
    obs, _ = batch
    params = _policy(True)
    key = jax.random.key(11)
    one = Embedder(mlp_features, label="sampled", chunk_rows=64)
    small = Embedder(mlp_features, label="sampled", chunk_rows=4)
    d = one.dim(params, (OBS,))
    a = one.write(params, obs, np.full((N, d), np.nan, np.float32), key=key)
    b = small.write(params, np.asarray(obs), np.full((N, d), np.nan, np.float32), key=key)
    # Same noise per row whatever the chunking; XLA may round the two programs differently.
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(a, np.asarray(one(params, obs, key=key)), **TOL)
    # row_offset: the rows 5.. of a batch equal a batch that starts at row 5.
    tail = np.asarray(one(params, obs[5:], key=key, row_offset=5))
    np.testing.assert_allclose(a[5:], tail, **TOL)


def test_write_errors_name_the_problem(batch):
    obs, _ = batch
    params = _policy(False)
    emb = Embedder(mlp_features, label="demo")
    d = emb.dim(params, (OBS,))
    with pytest.raises(ValueError, match="needs actions"):
        emb(params, obs)
    with pytest.raises(ValueError, match="out must have shape"):
        emb.write(params, obs, np.zeros((N + 1, d), np.float32), actions=obs[:, :A])
    frozen = np.zeros((N, d), np.float32)
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        emb.write(params, obs, frozen, actions=obs[:, :A])
    with pytest.raises(ValueError, match="label must be"):
        Embedder(mlp_features, label="mean")
    with pytest.raises(ValueError, match="closed_form"):
        Embedder(mlp_features, head=lambda p, h: (h, h), method="closed_form")
    with pytest.raises(ValueError, match="needs key"):
        Embedder(mlp_features, label="sampled")(params, obs)


def test_embeddings_written_into_a_loan_rank_like_a_copied_request(client):
    """Zero copy: chunks go straight into the loaned shared memory the selector reads."""
    params = _policy(False)
    emb = Embedder(mlp_features, chunk_rows=16)
    n_tasks, per_block, n_targets = 4, 5, 24
    obs = jax.random.normal(jax.random.key(21), (n_targets + n_tasks * per_block, OBS))
    d = emb.dim(params, (OBS,))
    block = np.repeat(np.arange(n_tasks, dtype=np.uint32), per_block)
    with client.loan(
        n_targets=n_targets,
        n_candidates=n_tasks * per_block,
        dim=d,
        n_blocks=n_tasks,
        n_tasks=n_tasks,
    ) as req:
        emb.write(params, obs[:n_targets], req.targets)
        emb.write(params, obs[n_targets:], req.candidates)
        req.candidate_block[:] = block
        req.block_task[:] = np.arange(n_tasks)
        zero_copy = req.send(objective="amf", batch_size=3)
    phi = np.asarray(emb(params, obs))
    copied = client.rank(
        targets=phi[:n_targets],
        candidates=phi[n_targets:],
        candidate_block=block,
        block_task=np.arange(n_tasks, dtype=np.uint32),
        objective="amf",
        batch_size=3,
    )
    np.testing.assert_array_equal(zero_copy.picks, copied.picks)
    np.testing.assert_array_equal(zero_copy.tasks, copied.tasks)
    np.testing.assert_allclose(zero_copy.scores, copied.scores, rtol=1e-6)


def test_write_embeddings_accepts_any_jitted_function():
    calls = []

    def fn(params, obs, actions, key, row_offset):
        calls.append(obs.shape[0])
        return obs * 2.0 + row_offset

    obs = np.arange(10, dtype=np.float32).reshape(5, 2)
    out = write_embeddings(fn, None, obs, np.zeros((5, 2), np.float32), chunk_rows=2)
    np.testing.assert_allclose(out[:, 0], [0, 4, 10, 14, 20])  # 2x + offset of the chunk
    assert calls == [2, 2, 2]  # the last chunk is padded to the same shape


# ------------------------------------------------------------------------------------------------
# flax (as documented in python/amf_selector/jax/README.md)


def test_flax_linen_policy_plugs_in(batch):
    nn = pytest.importorskip("flax.linen")
    obs, actions = batch

    class LinenPolicy(nn.Module):
        def setup(self):
            self.torso = nn.Dense(8)
            self.mean = nn.Dense(A)
            self.log_std = self.param("log_std", nn.initializers.constant(-0.5), (A,))

        def features(self, x):
            return jnp.tanh(self.torso(x))

        def __call__(self, x):
            return self.mean(self.features(x)), jnp.broadcast_to(self.log_std, (*x.shape[:-1], A))

    model = LinenPolicy()
    params = model.init(jax.random.key(0), obs)["params"]
    emb = Embedder(
        lambda p, x: model.apply({"params": p}, x, method=LinenPolicy.features),
        head_params=lambda p: {"mean": p["mean"], "log_std": {"bias": p["log_std"]}},
        label="demo",
    )
    got = np.asarray(emb(params, obs, actions=actions))

    def loss(p, x, a):  # the per-sample NLL of the flax model itself
        mean, log_std = model.apply({"params": p}, x[None])
        return gaussian_nll(mean[0], log_std[0], a)

    grads = [jax.grad(loss)(params, obs[i], actions[i]) for i in range(N)]
    want = np.stack(
        [
            np.asarray(ravel_pytree({"mean": g["mean"], "log_std": {"bias": g["log_std"]}})[0])
            for g in grads
        ]
    )
    np.testing.assert_allclose(got, want, **TOL)


def test_flax_nnx_policy_plugs_in(batch):
    nnx = pytest.importorskip("flax.nnx")
    obs, actions = batch

    class NnxPolicy(nnx.Module):
        def __init__(self, rngs):
            self.torso = nnx.Linear(OBS, 8, rngs=rngs)
            self.mean = nnx.Linear(8, A, rngs=rngs)
            self.log_std = nnx.Param(jnp.full((A,), -0.5))

        def features(self, x):
            return jnp.tanh(self.torso(x))

        def __call__(self, x):
            return self.mean(self.features(x)), jnp.broadcast_to(self.log_std[...], (A,))

    model = NnxPolicy(nnx.Rngs(0))
    graphdef, state = nnx.split(model)
    emb = Embedder(
        lambda s, x: nnx.merge(graphdef, s).features(x),
        head_params=lambda s: {
            "mean": {"kernel": s["mean"]["kernel"][...], "bias": s["mean"]["bias"][...]},
            "log_std": {"bias": s["log_std"][...]},
        },
        label="demo",
    )
    got = np.asarray(emb(state, obs, actions=actions))
    h = model.features(obs)
    head = {
        "mean": {"kernel": model.mean.kernel[...], "bias": model.mean.bias[...]},
        "log_std": {"bias": model.log_std[...]},
    }
    np.testing.assert_allclose(got, _per_sample_grads(head, h, actions), **TOL)
    mean, _ = model(obs[0])
    np.testing.assert_allclose(np.asarray(mean), np.asarray(dense_gaussian_head(head, h[0])[0]))
