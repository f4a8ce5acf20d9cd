"""Torch embeddings equal per-sample ``torch.autograd.grad`` of the same loss (float64 reference).

For every label x loss, on the closed form and the vmap(grad) path: a plain ``nn.Sequential``
Gaussian MLP, a (mean, log_std) pair with a state-independent log std, a head with a
nonlinearity inside, a 1x1 convolution head, an action-chunk head with a masked mean loss
(ACT's form) and a callable loss. Also: features and output gradients, chunked writes, the
``sampled`` label's determinism and independence of chunking, and the Fisher property of
``expected``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from amf_selector.torch import L1, LABELS, MSE, Embedder, GaussianNLL, row_noise
from policies import (
    HIDDEN,
    OBS,
    A,
    ChunkPolicy,
    ConvPolicy,
    NonlinearHeadPolicy,
    PairPolicy,
    assert_gram_close,
    deterministic_mlp,
    gaussian_mlp,
    gaussian_row_loss,
    l1_row_loss,
    mse_row_loss,
    per_sample_reference,
)

N = 13
SEED = 1234
METHODS = ("closed_form", "vmap_grad")
# Rows of one batch computed in chunks, or in two calls, against one call: float32 GEMMs of
# different batch sizes block (and so round) differently on some CPUs (seen on an AMD EPYC: 1 of
# 2,000 entries off by 3 ulp), so these agree to a few float32 ulp, not bit for bit.
SPLIT_TOL = {"rtol": 1e-5, "atol": 1e-6}


def _obs(n: int = N, seed: int = 1) -> torch.Tensor:
    return torch.randn(n, OBS, generator=torch.Generator().manual_seed(seed))


def _actions(shape: tuple[int, ...], seed: int = 2) -> torch.Tensor:
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed))


def _noise(shape: tuple[int, ...], kind: str, n: int = N) -> torch.Tensor:
    return row_noise(SEED, torch.arange(n), shape, kind=kind, dtype=torch.float64)


def _call(embedder: Embedder, obs, label: str, actions, **kw):
    if label == "demo":
        kw["actions"] = actions
    if label == "sampled":
        kw["seed"] = SEED
    return embedder(obs, **kw)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("label", LABELS)
def test_gaussian_mlp_equals_per_sample_grad(label, method):
    model = gaussian_mlp()
    obs, actions = _obs(), _actions((N, A))
    emb = _call(Embedder(model, "4", label=label, method=method), obs, label, actions)
    noise = _noise((A,), "normal")

    def loss(out, i):
        mean, log_std = out[0, :A], out[0, A:]
        return gaussian_row_loss(mean, log_std, label, actions[i].double(), noise[i])

    ref = per_sample_reference(model, "4", N, lambda m, i: m(obs[i : i + 1].double()), loss)
    assert emb.dtype == torch.float32 and emb.shape == (N, 2 * A * (HIDDEN + 1))
    assert_gram_close(emb, ref)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("label", LABELS)
@pytest.mark.parametrize("loss_name", ["mse", "l1"])
def test_deterministic_heads_equal_per_sample_grad(loss_name, label, method):
    model = deterministic_mlp()
    obs, actions = _obs(), _actions((N, A))
    scale = 0.5
    loss_obj = MSE(scale=scale) if loss_name == "mse" else L1(scale=scale)
    embedder = Embedder(model, "2", loss=loss_obj, label=label, method=method)
    emb = _call(embedder, obs, label, actions)
    kind = "normal" if loss_name == "mse" else "laplace"
    noise = _noise((A,), kind)
    row_loss = mse_row_loss if loss_name == "mse" else l1_row_loss

    def loss(out, i):
        return row_loss(out[0], label, actions[i].double(), noise[i], scale=scale)

    ref = per_sample_reference(model, "2", N, lambda m, i: m(obs[i : i + 1].double()), loss)
    assert_gram_close(emb, ref)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("label", LABELS)
def test_pair_layout_with_state_independent_log_std(label, method):
    model = PairPolicy()
    obs, actions = _obs(), _actions((N, A))
    embedder = Embedder(
        model, model.mean, loss=GaussianNLL(layout="pair"), label=label, method=method
    )
    emb = _call(embedder, obs, label, actions)
    noise = _noise((A,), "normal")

    def loss(out, i):
        mean, log_std = out
        return gaussian_row_loss(mean[0], log_std, label, actions[i].double(), noise[i])

    ref = per_sample_reference(model, "mean", N, lambda m, i: m(obs[i : i + 1].double()), loss)
    assert emb.shape == (N, A * (HIDDEN + 1))
    assert_gram_close(emb, ref)


@pytest.mark.parametrize("label", LABELS)
def test_head_with_a_nonlinearity_uses_vmap(label):
    model = NonlinearHeadPolicy()
    obs, actions = _obs(), _actions((N, A))
    embedder = Embedder(model, "head", label=label)
    assert embedder.method == "vmap_grad"
    emb = _call(embedder, obs, label, actions)
    noise = _noise((A,), "normal")

    def loss(out, i):
        return gaussian_row_loss(out[0, :A], out[0, A:], label, actions[i].double(), noise[i])

    ref = per_sample_reference(model, "head", N, lambda m, i: m(obs[i : i + 1].double()), loss)
    assert_gram_close(emb, ref)


@pytest.mark.parametrize("label", LABELS)
@pytest.mark.parametrize("loss_name", ["mse", "l1"])
def test_conv_head_uses_vmap(loss_name, label):
    model = ConvPolicy()
    obs = torch.randn(N, 2, model.length, generator=torch.Generator().manual_seed(5))
    actions = _actions((N, A, model.length))
    embedder = Embedder(model, "head", loss=loss_name, label=label)
    assert embedder.method == "vmap_grad"
    emb = _call(embedder, obs, label, actions)
    kind = "normal" if loss_name == "mse" else "laplace"
    noise = _noise((A, model.length), kind)
    row_loss = mse_row_loss if loss_name == "mse" else l1_row_loss

    def loss(out, i):
        return row_loss(out[0], label, actions[i].double(), noise[i])

    ref = per_sample_reference(model, "head", N, lambda m, i: m(obs[i : i + 1].double()), loss)
    assert emb.shape == (N, A * 5 + A)
    assert_gram_close(emb, ref)


def _chunk_batch(n: int = N):
    model = ChunkPolicy()
    g = torch.Generator().manual_seed(7)
    batch = {
        "observation.state": torch.randn(n, OBS, generator=g),
        "action": torch.randn(n, model.chunk, A, generator=g),
        "action_is_pad": torch.rand(n, model.chunk, generator=g) < 0.3,
    }
    return model, batch


def _act_l1_reference(model, batch, n=N):
    valid = (~batch["action_is_pad"]).double()

    def loss(out, i):
        err = torch.abs(batch["action"][i].double() - out[0][0]) * valid[i][:, None]
        return err.sum() / (model.chunk * A)  # ACT: masked L1, mean over chunk x A

    def forward(m, i):
        return m({"observation.state": batch["observation.state"][i : i + 1].double()})

    return per_sample_reference(model, "action_head", n, forward, loss)


@pytest.mark.parametrize("method", METHODS)
def test_action_chunk_with_masked_mean_l1(method):
    model, batch = _chunk_batch()
    embedder = Embedder(
        model,
        "action_head",
        loss=L1(reduction="mean"),
        label="demo",
        method=method,
        output=lambda returned: returned[0],
    )
    emb = embedder(batch, actions=batch["action"], mask=~batch["action_is_pad"])
    assert emb.shape == (N, A * (HIDDEN + 1))
    assert_gram_close(emb, _act_l1_reference(model, batch))


@pytest.mark.parametrize("method", METHODS)
def test_callable_loss_on_the_head_output(method):
    model, batch = _chunk_batch()

    def act_l1(actions_hat, target, action_is_pad):
        err = torch.abs(target - actions_hat) * (~action_is_pad).unsqueeze(-1)
        return err.mean(dim=(1, 2))

    embedder = Embedder(model, "action_head", loss=act_l1, output="head", method=method)
    assert embedder.label == "demo"
    emb = embedder(
        batch, actions=batch["action"], loss_inputs={"action_is_pad": batch["action_is_pad"]}
    )
    assert_gram_close(emb, _act_l1_reference(model, batch))


def test_features_are_the_head_input():
    model = gaussian_mlp()
    obs = _obs()
    emb = Embedder(model, "4", embedding="features")(obs)
    with torch.no_grad():
        h = model[:4](obs)
    np.testing.assert_allclose(emb.numpy(), h.numpy(), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("label", ["demo", "sampled"])
def test_output_gradient_is_the_gradient_wrt_the_head_output(label):
    model = gaussian_mlp()
    obs, actions = _obs(), _actions((N, A))
    emb = _call(Embedder(model, "4", embedding="output_gradient", label=label), obs, label, actions)
    noise = _noise((A,), "normal")
    model64 = model.double()
    ref = []
    for i in range(N):
        out = model64(obs[i : i + 1].double())
        z = out.detach().requires_grad_(True)
        loss = gaussian_row_loss(z[0, :A], z[0, A:], label, actions[i].double(), noise[i])
        ref.append(torch.autograd.grad(loss, z)[0][0].numpy())
    assert emb.shape == (N, 2 * A)
    np.testing.assert_allclose(emb.numpy(), np.stack(ref), rtol=1e-5, atol=1e-6)


def test_output_gradient_expected_is_the_fisher_coefficients():
    model = gaussian_mlp()
    obs = _obs()
    emb = Embedder(model, "4", embedding="output_gradient")(obs)
    with torch.no_grad():
        log_std = model(obs)[:, A:]
    expected = torch.cat([torch.exp(-log_std), torch.full_like(log_std, 2.0**0.5)], dim=1)
    np.testing.assert_allclose(emb.numpy(), expected.numpy(), rtol=1e-6)


@pytest.mark.parametrize("label", LABELS)
def test_chunked_write_equals_one_call(label):
    model = gaussian_mlp()
    obs, actions = _obs(37), _actions((37, A))
    whole = _call(Embedder(model, "4", label=label), obs, label, actions).numpy()
    embedder = Embedder(model, "4", label=label, chunk_rows=5)
    out = np.full_like(whole, np.nan)
    kw = {"actions": actions} if label == "demo" else {"seed": SEED} if label == "sampled" else {}
    assert embedder.write(obs, out=out, **kw) is out
    np.testing.assert_allclose(out, whole, **SPLIT_TOL)
    np.testing.assert_allclose(_call(embedder, obs, label, actions).numpy(), whole, **SPLIT_TOL)


def test_write_into_row_slices_of_one_array():
    model = gaussian_mlp()
    embedder = Embedder(model, "4", chunk_rows=4)
    a, b = _obs(9, seed=3), _obs(6, seed=4)
    out = np.zeros((15, embedder.dim()), np.float32)
    embedder.write(a, out=out[:9])
    embedder.write(b, out=out[9:])
    np.testing.assert_allclose(out, embedder(torch.cat([a, b])).numpy(), **SPLIT_TOL)


def test_sampled_is_deterministic_and_independent_of_chunking():
    model = gaussian_mlp()
    obs = _obs(40)
    first = Embedder(model, "4", label="sampled")(obs, seed=7)
    again = Embedder(model, "4", label="sampled")(obs, seed=7)
    assert torch.equal(first, again)
    other_seed = Embedder(model, "4", label="sampled")(obs, seed=8)
    assert not torch.allclose(first, other_seed)
    chunked = Embedder(model, "4", label="sampled", chunk_rows=3)(obs, seed=7)
    torch.testing.assert_close(chunked, first, **SPLIT_TOL)
    # A batch split in two calls with row_offset gives the rows of the whole batch.
    tail = Embedder(model, "4", label="sampled")(obs[25:], seed=7, row_offset=25)
    torch.testing.assert_close(tail, first[25:], **SPLIT_TOL)
    # Without the offset those rows get other noise.
    assert not torch.allclose(Embedder(model, "4", label="sampled")(obs[25:], seed=7), first[25:])


def test_expected_norm_is_the_expected_gradient_norm():
    """||phi_expected||^2 = E_a ||grad NLL(a)||^2 under a ~ pi (Monte Carlo over draws)."""
    model = gaussian_mlp()
    obs, draws = _obs(4), 5000
    expected = Embedder(model, "4")(obs).double().pow(2).sum(dim=1)
    # Each repeated row is a global row of its own, so it gets its own noise: 5000 draws per state.
    sampled = Embedder(model, "4", label="sampled")(obs.repeat(draws, 1), seed=3)
    norms = sampled.double().pow(2).sum(dim=1).reshape(draws, 4)
    mc, se = norms.mean(dim=0), norms.std(dim=0) / draws**0.5
    assert torch.all(torch.abs(mc - expected) < 4 * se), (mc, expected, se)
    assert torch.all(se < 0.05 * expected)  # the check has power


def test_float64_model_gives_float32_embeddings():
    model = gaussian_mlp().double()
    obs = _obs().double()
    emb = Embedder(model, "4")(obs)
    assert emb.dtype == torch.float32
    ref = Embedder(gaussian_mlp(), "4")(obs.float())
    torch.testing.assert_close(emb, ref, rtol=1e-5, atol=1e-6)


def test_keyword_inputs_and_grad_mode_are_left_alone():
    class Keyword(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = gaussian_mlp()

        def forward(self, *, obs: torch.Tensor, scale: float) -> torch.Tensor:
            return self.net(obs * scale)

    model = Keyword()
    obs = _obs()
    with torch.no_grad():
        emb = Embedder(model, "net.4")(obs=obs, scale=2.0)
    assert torch.is_grad_enabled()
    torch.testing.assert_close(emb, Embedder(gaussian_mlp(), "4")(obs * 2.0))
    assert all(p.grad is None for p in model.parameters())


def test_works_under_inference_mode():
    model, obs = gaussian_mlp(), _obs()
    ref = Embedder(model, "4", label="demo")(obs, actions=_actions((N, A)))
    with torch.inference_mode():
        got = Embedder(model, "4", label="demo")(obs.clone(), actions=_actions((N, A)))
    torch.testing.assert_close(got, ref)


def test_noise_is_a_function_of_seed_row_and_element():
    full = row_noise(3, torch.arange(1000), (4,))
    some = row_noise(3, torch.tensor([999, 0, 500]), (4,))
    assert torch.equal(some, full[[999, 0, 500]])
    assert full.shape == (1000, 4) and full.dtype == torch.float32
    x = full.double().flatten()
    assert abs(float(x.mean())) < 0.06 and abs(float(x.std()) - 1.0) < 0.05
    corr = np.corrcoef(full.numpy().T)
    assert np.max(np.abs(corr - np.eye(4))) < 0.1
    lap = row_noise(3, torch.arange(4000), (1,), kind="laplace").double()
    assert abs(float(lap.mean())) < 0.08 and abs(float(lap.abs().mean()) - 1.0) < 0.05
    assert not torch.equal(row_noise(4, torch.arange(10), (4,)), full[:10])
