"""Trajectory log-likelihoods ``sum_t log pi(a_t | s_t, c)`` against a direct float64 loop.

The direct computation runs the policy on one (state, task) at a time and writes the Gaussian
log density out in numpy; the batched function must agree for every trajectory x task, with
padding masked, whatever the chunking.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from amf_selector.torch import L1, GaussianNLL, trajectory_log_likelihoods
from policies import A, gaussian_mlp

M, L, T, S = 7, 6, 4, 3  # trajectories, steps, tasks, state size (obs = state + one-hot task)


def _observe(states: torch.Tensor, tasks: torch.Tensor) -> torch.Tensor:
    return torch.cat([states, torch.nn.functional.one_hot(tasks, T).to(states.dtype)], dim=-1)


@pytest.fixture(scope="module")
def data():
    g = torch.Generator().manual_seed(11)
    policy = gaussian_mlp(obs=S + T)
    states = torch.randn(M, L, S, generator=g)
    actions = torch.randn(M, L, A, generator=g)
    return policy, states, actions


def _direct(policy, states, actions, mask=None) -> np.ndarray:
    policy64 = copy.deepcopy(policy).double()
    out = np.zeros((M, T))
    for i in range(M):
        for c in range(T):
            for t in range(L):
                if mask is not None and not mask[i, t]:
                    continue
                obs = np.concatenate([states[i, t].double().numpy(), np.eye(T)[c]])
                with torch.no_grad():
                    y = policy64(torch.from_numpy(obs)[None])[0].numpy()
                mean, log_std = y[:A], y[A:]
                a = actions[i, t].double().numpy()
                z = (a - mean) / np.exp(log_std)
                out[i, c] += np.sum(-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi))
    return out


def _gaussian_log_prob(policy):
    nll = GaussianNLL()
    return lambda s, c, a: nll.log_prob(policy(_observe(s, c)), a)


@pytest.mark.parametrize("chunk_rows", [1, 50, 100_000])
def test_matches_a_direct_loop(data, chunk_rows):
    policy, states, actions = data
    got = trajectory_log_likelihoods(
        _gaussian_log_prob(policy), states, actions, n_tasks=T, chunk_rows=chunk_rows
    )
    assert got.shape == (M, T) and got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), _direct(policy, states, actions), rtol=1e-5, atol=1e-4)


def test_padding_is_masked_even_when_it_is_not_finite(data):
    policy, states, actions = data
    mask = torch.ones(M, L, dtype=torch.bool)
    mask[2, 4:] = False
    mask[5, 1:] = False
    padded = states.clone()
    padded[~mask] = float("nan")
    got = trajectory_log_likelihoods(
        _gaussian_log_prob(policy), padded, actions, n_tasks=T, mask=mask
    )
    ref = _direct(policy, states, actions, mask=mask.numpy())
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-4)


def test_laplace_log_prob_of_a_deterministic_head():
    g = torch.Generator().manual_seed(3)
    y, a = torch.randn(5, 2, 3, generator=g), torch.randn(5, 2, 3, generator=g)
    got = L1(scale=0.3).log_prob(y, a)
    ref = np.sum(-np.abs(a.numpy() - y.numpy()) / 0.3 - math.log(0.6), axis=(1, 2))
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5)


def test_errors_name_the_problem(data):
    policy, states, actions = data
    log_prob = _gaussian_log_prob(policy)
    with pytest.raises(ValueError, match=r"actions must have shape \(7, 6, \.\.\.\)"):
        trajectory_log_likelihoods(log_prob, states, actions[:, :5], n_tasks=T)
    with pytest.raises(ValueError, match=r"mask must have shape \(7, 6\)"):
        trajectory_log_likelihoods(log_prob, states, actions, n_tasks=T, mask=torch.ones(7))
    with pytest.raises(ValueError, match="n_tasks must be >= 1"):
        trajectory_log_likelihoods(log_prob, states, actions, n_tasks=0)
    with pytest.raises(ValueError, match=r"log_prob must return shape \(168,\)"):
        trajectory_log_likelihoods(lambda s, c, a: s.sum(), states, actions, n_tasks=T)
    bad = states.clone()
    bad[3, 2, 0] = float("nan")
    with pytest.raises(
        ValueError, match="4 trajectory log-likelihood.*not finite.*trajectory 3, task 0"
    ):
        trajectory_log_likelihoods(log_prob, bad, actions, n_tasks=T)
