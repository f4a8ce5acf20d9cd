"""Embeddings beyond the last layer, and their CountSketch, against independent references.

* ``params="all" | "trainable" | names`` equal per-sample ``torch.autograd.grad`` of the same
  loss on a float64 copy of the model (the reference of ``policies.py``), for every label x
  loss, on both methods (``vmap_grad``, ``loop``), including LoRA adapters made by ``peft``;
* the sketch is exactly :func:`amf_selector.countsketch.countsketch` (numpy) of those exact
  rows, whatever the chunking, the memory bound or the parameter grouping;
* over many seeds the sketched kernel is unbiased with the stated variance, on random models;
* the memory bound holds (the largest per-sample gradient block formed, and torch's own
  allocation records);
* bad arguments are refused with errors naming the field and the limit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from amf_selector.countsketch import countsketch, countsketch_variance
from amf_selector.space import common_space
from amf_selector.torch import L1, LABELS, MSE, Embedder, GaussianNLL, row_noise
from policies import (
    HIDDEN,
    OBS,
    A,
    ChunkPolicy,
    ConvPolicy,
    PairPolicy,
    assert_gram_close,
    deterministic_mlp,
    gaussian_mlp,
    gaussian_row_loss,
    l1_row_loss,
    mse_row_loss,
    per_sample_reference,
)

N = 9
SEED = 321
GRAD_METHODS = ("vmap_grad", "loop")


def _obs(n: int = N, seed: int = 1) -> torch.Tensor:
    return torch.randn(n, OBS, generator=torch.Generator().manual_seed(seed))


def _actions(shape: tuple[int, ...], seed: int = 2) -> torch.Tensor:
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed))


def _noise(shape: tuple[int, ...], kind: str, n: int = N) -> torch.Tensor:
    return row_noise(SEED, torch.arange(n), shape, kind=kind, dtype=torch.float64)


def _label_kw(label: str, actions: torch.Tensor) -> dict:
    if label == "demo":
        return {"actions": actions}
    if label == "sampled":
        return {"seed": SEED}
    return {}


def _everything(_name: str, _p: nn.Parameter) -> bool:
    return True


# ----------------------------------------------------------------------------------------------
# Exact rows beyond the last layer


@pytest.mark.parametrize("method", GRAD_METHODS)
@pytest.mark.parametrize("label", LABELS)
def test_all_parameters_of_a_gaussian_mlp_equal_per_sample_grad(label, method):
    model = gaussian_mlp()
    obs, actions = _obs(), _actions((N, A))
    embedder = Embedder(model, params="all", label=label, method=method, chunk_rows=4)
    emb = embedder(obs, **_label_kw(label, actions))
    noise = _noise((A,), "normal")

    def loss(out, i):
        return gaussian_row_loss(out[0, :A], out[0, A:], label, actions[i].double(), noise[i])

    forward = lambda m, i: m(obs[i : i + 1].double())  # noqa: E731
    ref = per_sample_reference(model, None, N, forward, loss, params=_everything)
    assert emb.shape == (N, sum(p.numel() for p in model.parameters()))
    assert_gram_close(emb, ref)


@pytest.mark.parametrize("method", GRAD_METHODS)
@pytest.mark.parametrize("label", LABELS)
@pytest.mark.parametrize("loss_name", ["mse", "l1"])
def test_named_layers_of_a_deterministic_mlp_equal_per_sample_grad(loss_name, label, method):
    model = deterministic_mlp()
    obs, actions = _obs(), _actions((N, A))
    loss_obj = MSE(scale=0.5) if loss_name == "mse" else L1(scale=0.5)
    # A module name ("0": the first Linear, both its weight and bias) and a parameter name.
    embedder = Embedder(model, params=["2.weight", "0"], loss=loss_obj, label=label, method=method)
    emb = embedder(obs, **_label_kw(label, actions))
    noise = _noise((A,), "normal" if loss_name == "mse" else "laplace")
    row_loss = mse_row_loss if loss_name == "mse" else l1_row_loss

    def loss(out, i):
        return row_loss(out[0], label, actions[i].double(), noise[i], scale=0.5)

    chosen = lambda name, _p: name in ("0.weight", "0.bias", "2.weight")  # noqa: E731
    ref = per_sample_reference(
        model, None, N, lambda m, i: m(obs[i : i + 1].double()), loss, params=chosen
    )
    assert embedder.selection.names == ("0.weight", "0.bias", "2.weight")  # model order
    assert_gram_close(emb, ref)


@pytest.mark.parametrize("method", GRAD_METHODS)
def test_a_log_std_parameter_after_the_head_is_differentiated_too(method):
    model = PairPolicy()
    obs, actions = _obs(), _actions((N, A))
    embedder = Embedder(
        model, params="all", loss=GaussianNLL(layout="pair"), label="demo", method=method
    )
    emb = embedder(obs, actions=actions)

    def loss(out, i):
        mean, log_std = out
        return gaussian_row_loss(mean[0], log_std, "demo", actions[i].double(), None)

    forward = lambda m, i: m(obs[i : i + 1].double())  # noqa: E731
    ref = per_sample_reference(model, None, N, forward, loss, params=_everything)
    assert "log_std" in embedder.selection.names
    assert_gram_close(emb, ref)


@pytest.mark.parametrize("method", GRAD_METHODS)
def test_a_conv_net_and_an_action_chunk_with_a_masked_mean_l1(method):
    conv = ConvPolicy()
    x = torch.randn(N, 2, conv.length, generator=torch.Generator().manual_seed(5))
    y = _actions((N, A, conv.length))
    emb = Embedder(conv, params="all", loss="mse", label="demo", method=method)(x, actions=y)
    ref = per_sample_reference(
        conv,
        None,
        N,
        lambda m, i: m(x[i : i + 1].double()),
        lambda out, i: mse_row_loss(out[0], "demo", y[i].double(), None),
        params=_everything,
    )
    assert_gram_close(emb, ref)

    chunk = ChunkPolicy()
    g = torch.Generator().manual_seed(7)
    batch = {"observation.state": torch.randn(N, OBS, generator=g)}
    target = torch.randn(N, chunk.chunk, A, generator=g)
    pad = torch.rand(N, chunk.chunk, generator=g) < 0.3
    embedder = Embedder(
        chunk,
        params="all",
        loss=L1(reduction="mean"),
        label="demo",
        output=lambda returned: returned[0],
        method=method,
    )
    emb = embedder(batch, actions=target, mask=~pad)

    def act_l1(out, i):
        err = torch.abs(target[i].double() - out[0][0]) * (~pad[i]).double()[:, None]
        return err.sum() / (chunk.chunk * A)

    def forward(m, i):
        return m({"observation.state": batch["observation.state"][i : i + 1].double()})

    ref = per_sample_reference(chunk, None, N, forward, act_l1, params=_everything)
    assert_gram_close(emb, ref)


@pytest.mark.parametrize("method", GRAD_METHODS)
def test_a_callable_loss_and_the_heads_output(method):
    model = gaussian_mlp()
    obs, target = _obs(), _actions((N, 2 * A))

    def squared(prediction, actions):
        return ((prediction - actions) ** 2).sum(dim=1)

    embedder = Embedder(model, "4", params=["2", "4"], loss=squared, output="head", method=method)
    emb = embedder(obs, actions=target)
    ref = per_sample_reference(
        model,
        None,
        N,
        lambda m, i: m(obs[i : i + 1].double()),
        lambda out, i: ((out[0] - target[i].double()) ** 2).sum(),
        params=lambda name, _p: name.startswith(("2.", "4.")),
    )
    assert_gram_close(emb, ref)


def test_peft_lora_adapters_are_the_trainable_parameters():
    peft = pytest.importorskip("peft")  # pinned in python/requirements-torch.txt
    base = deterministic_mlp()
    config = peft.LoraConfig(r=2, lora_alpha=4, target_modules=["0", "2"], init_lora_weights=False)
    model = peft.get_peft_model(base, config).eval()
    obs, actions = _obs(), _actions((N, A))
    embedder = Embedder(model, params="trainable", loss="mse", label="demo")
    names = embedder.selection.names
    assert names and all("lora_" in n for n in names), names
    assert embedder.n_parameters == (2 * OBS + HIDDEN * 2) + (2 * HIDDEN + A * 2)  # A, B
    emb = embedder(obs, actions=actions)
    ref = per_sample_reference(
        model,
        None,
        N,
        lambda m, i: m(obs[i : i + 1].double()),
        lambda out, i: mse_row_loss(out[0], "demo", actions[i].double(), None),
        params=lambda _n, p: p.requires_grad,
    )
    assert_gram_close(emb, ref)
    # The frozen base weights were left alone (no gradient, requires_grad unchanged).
    assert all(p.grad is None for p in model.parameters())
    assert not any(p.requires_grad for n, p in model.named_parameters() if "lora_" not in n)


def test_hand_built_low_rank_adapter_through_names():
    class LowRank(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.base = nn.Linear(OBS, A)
            self.down = nn.Linear(OBS, 2, bias=False)
            self.up = nn.Linear(2, A, bias=False)
            self.base.requires_grad_(False)

        def forward(self, x):
            return self.base(x) + self.up(self.down(x))

    model = LowRank().eval()
    obs, actions = _obs(), _actions((N, A))
    trainable = Embedder(model, params="trainable", loss="mse", label="demo")
    named = Embedder(model, params=["down", "up"], loss="mse", label="demo")
    assert trainable.selection.names == named.selection.names == ("down.weight", "up.weight")
    ref = per_sample_reference(
        model,
        None,
        N,
        lambda m, i: m(obs[i : i + 1].double()),
        lambda out, i: mse_row_loss(out[0], "demo", actions[i].double(), None),
        params=lambda n, _p: n in ("down.weight", "up.weight"),
    )
    assert_gram_close(trainable(obs, actions=actions), ref)
    assert torch.equal(trainable(obs, actions=actions), named(obs, actions=actions))


# ----------------------------------------------------------------------------------------------
# The sketch: exactly the numpy CountSketch of the exact rows


@pytest.mark.parametrize("params", ["last", "all"])
def test_sketch_is_the_countsketch_of_the_exact_rows(params):
    model = gaussian_mlp()
    obs = _obs(40)
    exact = Embedder(model, "4", params=params)(obs).double().numpy()
    for k, seed in ((16, 0), (100, 2**40 + 3)):
        sketched = Embedder(model, "4", params=params, sketch=k, sketch_seed=seed)(obs)
        assert sketched.shape == (40, k) and sketched.dtype == torch.float32
        np.testing.assert_allclose(
            sketched.numpy(), countsketch(exact, k, seed), rtol=1e-5, atol=1e-5
        )


def test_sketch_does_not_depend_on_chunks_memory_bound_or_method():
    model = gaussian_mlp()
    obs = _obs(30)
    kw = {"params": "all", "sketch": 32, "sketch_seed": 5}
    ref = Embedder(model, **kw)(obs)
    again = Embedder(model, **kw)(obs)
    assert torch.equal(ref, again)  # deterministic
    small = Embedder(model, **kw, chunk_rows=7, max_grad_bytes=4 * 136)  # r = 1, 3 groups
    assert len(small._deep.plan.groups) == 3 and small._deep.plan.rows == 1
    loop = Embedder(model, **kw, method="loop", chunk_rows=4)
    for other in (small(obs), loop(obs)):
        torch.testing.assert_close(other, ref, rtol=1e-5, atol=1e-6)
    out = np.zeros((30, 32), np.float32)
    small.write(obs, out=out)
    torch.testing.assert_close(torch.from_numpy(out), ref, rtol=1e-5, atol=1e-6)
    other_seed = Embedder(model, params="all", sketch=32, sketch_seed=6)(obs)
    assert not torch.allclose(other_seed, ref)


def test_sketched_kernel_is_unbiased_with_the_stated_variance():
    """Mean and spread of <S phi_a, S phi_b> over seeds against the exact kernel, on random models.

    For each of 3 random models, 300 seeds: every entry's mean lies within 4.5 standard errors
    (from the stated variance) of the exact entry, and the pooled ratio of empirical to stated
    variance is within 15% of 1 (its sampling error at 300 seeds is about 8%).
    """
    k, seeds = 24, 300
    ratios = []
    for model_seed in range(3):
        model = gaussian_mlp(seed=model_seed)
        obs = _obs(6, seed=10 + model_seed)
        exact = Embedder(model, params="all")(obs).double().numpy()
        gram = exact @ exact.T
        var = countsketch_variance(exact, exact, k)
        samples = np.stack(
            [
                (lambda s: s @ s.T)(
                    Embedder(model, params="all", sketch=k, sketch_seed=seed)(obs).double().numpy()
                )
                for seed in range(seeds)
            ]
        )
        z = (samples.mean(0) - gram) / np.sqrt(var / seeds)
        assert np.max(np.abs(z)) < 4.5, f"model {model_seed}: |z| up to {np.max(np.abs(z)):.2f}"
        ratios.append(samples.var(0, ddof=1).sum() / var.sum())
    ratio = float(np.mean(ratios))
    assert 0.85 < ratio < 1.15, f"empirical / stated variance = {ratio:.3f}"


def test_memory_bound_holds_for_the_gradient_blocks_and_torchs_allocations():
    model = nn.Sequential(
        nn.Linear(OBS, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 2 * A)
    ).eval()
    obs = _obs(16)
    bound = 4 * 64 * 64 + 4 * 64  # one row of the largest layer and a little more
    bounded = Embedder(model, params="all", sketch=64, max_grad_bytes=bound)
    free = Embedder(model, params="all", sketch=64)
    plan = bounded._deep.plan
    assert plan.rows == 1 and plan.peak_bytes <= bound
    assert free._deep.plan.rows == free.chunk_rows  # all 16 rows of the chunk at once

    def largest_allocation(embedder):
        cpu = [torch.profiler.ProfilerActivity.CPU]
        with torch.profiler.profile(activities=cpu, profile_memory=True) as prof:
            embedder(obs)
        return max(e.self_cpu_memory_usage for e in prof.events())

    torch.testing.assert_close(bounded(obs), free(obs), rtol=1e-5, atol=1e-6)
    assert bounded._deep.largest_block_bytes <= bound
    assert free._deep.largest_block_bytes == 4 * 16 * 64 * 64  # the check can fail
    # torch's allocator: no single op of the bounded run allocates more than the bound
    # (the unbounded run does: its per-sample gradients of one layer for 16 rows at once).
    assert largest_allocation(bounded) <= bound
    assert largest_allocation(free) >= 4 * 16 * 64 * 64


# ----------------------------------------------------------------------------------------------
# Spaces and errors


def test_space_records_parameters_sketch_and_seed():
    model = gaussian_mlp()
    last = Embedder(model, "4")
    assert last.space.params == "last" and last.space.sketch is None
    assert last.space.dim == last.dim() == last.n_parameters
    targets = Embedder(model, params="all", sketch=64, sketch_seed=9)
    demo = Embedder(model, params="all", sketch=64, sketch_seed=9, label="demo")
    space = common_space(targets.space, demo.space)
    assert (space.params, space.sketch, space.k, space.seed, space.dim) == (
        "all",
        "countsketch",
        64,
        9,
        64,
    )
    with pytest.raises(ValueError, match="differ in seed"):
        common_space(targets.space, Embedder(model, params="all", sketch=64, sketch_seed=1).space)
    with pytest.raises(ValueError, match="differ in params"):
        common_space(targets.space, Embedder(model, "4", sketch=64, sketch_seed=9).space)


def test_bad_parameter_and_sketch_arguments_are_refused():
    model = gaussian_mlp()
    with pytest.raises(ValueError, match="params must be one of"):
        Embedder(model, "4", params="everything")
    with pytest.raises(ValueError, match="'nope', which is neither a parameter nor a module"):
        Embedder(model, params=["nope"])
    with pytest.raises(ValueError, match="empty list"):
        Embedder(model, params=[])
    frozen = gaussian_mlp().requires_grad_(False)
    with pytest.raises(ValueError, match="'trainable' selected nothing"):
        Embedder(frozen, params="trainable")
    with pytest.raises(ValueError, match="head is required"):
        Embedder(model)
    with pytest.raises(ValueError, match="closed_form' is the last layer's"):
        Embedder(model, params="all", method="closed_form")
    with pytest.raises(ValueError, match="method='loop' is for params beyond"):
        Embedder(model, "4", method="loop")
    with pytest.raises(ValueError, match="embedding='features' differentiates none"):
        Embedder(model, "4", embedding="features", sketch=8)
    with pytest.raises(ValueError, match=r"sketch \(the width k\) must be in \[1, 2\*\*31\]"):
        Embedder(model, "4", sketch=0)
    with pytest.raises(TypeError, match="sketch_seed must be an int"):
        Embedder(model, "4", sketch=8, sketch_seed=1.5)
    with pytest.raises(ValueError, match=r"sketch_seed must be in \[0, 2\*\*64\)"):
        Embedder(model, "4", sketch=8, sketch_seed=-1)
    with pytest.raises(ValueError, match="gradient of parameter '2.weight'.*at least 512"):
        Embedder(model, params="all", max_grad_bytes=500)
    with pytest.raises(ValueError, match="last-layer gradient"):
        Embedder(model, "4", sketch=8, max_grad_bytes=100)
    out = np.zeros((3, 9), np.float32)
    with pytest.raises(ValueError, match=r"out must have shape \(3, 8\)"):
        Embedder(model, params="all", sketch=8).write(_obs(3), out=out)


def test_a_model_vmap_cannot_trace_gets_a_hint_and_works_with_loop():
    class Branchy(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = gaussian_mlp()

        def forward(self, x):
            out = self.net(x)
            return out if float(out.sum().item()) > -math.inf else -out  # .item(): no vmap

    model = Branchy().eval()
    obs = _obs()
    with pytest.raises(RuntimeError, match="needs Embedder\\(method='loop'\\)"):
        Embedder(model, params="all")(obs)
    emb = Embedder(model, params="all", method="loop")(obs)
    assert_gram_close(emb, Embedder(model.net, params="all")(obs).double().numpy())
