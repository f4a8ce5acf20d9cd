"""The adaptive prior ``pi = alpha(c) pi_theta + (1 - alpha(c)) pi_0`` of a torch Gaussian policy.

Log-probabilities and the loss against the mixture density written out in numpy; the prior is
frozen and stays in eval mode; training on one task's demonstrations moves that task's alpha
toward 1 and leaves the others at alpha0; the mode and the samples pick components as stated.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from amf_selector.torch import AdaptivePrior, GaussianNLL, trajectory_log_likelihoods
from policies import OBS, A, PairPolicy, gaussian_mlp

T = 3


def _moved(model: nn.Module, by: float = 0.5) -> nn.Module:
    with torch.no_grad():
        for p in model.parameters():
            p.add_(by * torch.randn(p.shape, generator=torch.Generator().manual_seed(9)))
    return model


def _gauss_logpdf(a: np.ndarray, mean: np.ndarray, log_std: np.ndarray) -> np.ndarray:
    z = (a - mean) / np.exp(log_std)
    return np.sum(-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def _mixture(seed: int = 0) -> AdaptivePrior:
    mixed = AdaptivePrior(gaussian_mlp(seed), n_tasks=T, alpha0=0.3, strength=0.2)
    _moved(mixed.policy)  # pi_theta != pi_0
    with torch.no_grad():
        mixed.alpha_logit.copy_(torch.tensor([-1.0, 0.5, 2.0]))
    return mixed


def test_initial_state():
    policy = gaussian_mlp()
    mixed = AdaptivePrior(policy, n_tasks=T)
    assert mixed.policy is policy and mixed.prior is not policy
    torch.testing.assert_close(mixed.alpha(torch.arange(T)), torch.full((T,), 0.2))
    assert all(not p.requires_grad for p in mixed.prior.parameters())
    assert all(p.requires_grad for p in mixed.policy.parameters())
    for a, b in zip(mixed.policy.parameters(), mixed.prior.parameters(), strict=True):
        assert torch.equal(a, b) and a.data_ptr() != b.data_ptr()
    mixed.train()
    assert mixed.policy.training and not mixed.prior.training
    assert float(mixed.penalty().detach()) == 0.0


def test_log_prob_is_the_mixture_density():
    mixed = _mixture()
    g = torch.Generator().manual_seed(1)
    obs, action = torch.randn(8, OBS, generator=g), torch.randn(8, A, generator=g)
    task = torch.tensor([0, 1, 2, 0, 1, 2, 2, 1])
    got = mixed.log_prob(obs, task, action).detach().numpy()
    with torch.no_grad():
        y_t, y_0 = mixed.policy(obs).double().numpy(), mixed.prior(obs).double().numpy()
    alpha = 1 / (1 + np.exp(-np.array([-1.0, 0.5, 2.0])))[task.numpy()]
    a = action.double().numpy()
    dens = alpha * np.exp(_gauss_logpdf(a, y_t[:, :A], y_t[:, A:])) + (1 - alpha) * np.exp(
        _gauss_logpdf(a, y_0[:, :A], y_0[:, A:])
    )
    np.testing.assert_allclose(got, np.log(dens), rtol=1e-5)


def test_loss_and_its_gradients():
    mixed = _mixture()
    g = torch.Generator().manual_seed(2)
    obs, action = torch.randn(6, OBS, generator=g), torch.randn(6, A, generator=g)
    task = torch.tensor([0, 0, 1, 1, 2, 2])
    mask = torch.tensor([1.0, 1.0, 0.0, 1.0, 1.0, 0.0])
    loss = mixed.loss(obs, task, action, mask)
    logp = mixed.log_prob(obs, task, action).detach()
    penalty = 0.2 * float(((torch.tensor([-1.0, 0.5, 2.0]) - math.log(0.3 / 0.7)) ** 2).sum())
    ref = (penalty - float((logp * mask).sum())) / 4.0
    assert math.isclose(float(loss.detach()), ref, rel_tol=1e-5)
    loss.backward()
    assert all(p.grad is not None for p in mixed.policy.parameters())
    assert all(p.grad is None for p in mixed.prior.parameters())
    assert mixed.alpha_logit.grad is not None and torch.all(mixed.alpha_logit.grad != 0)


def test_mix_takes_any_components_log_likelihoods():
    # What a non-Gaussian policy (ACT's Laplace chunks) uses: the weights and the penalty alone.
    mixed = _mixture()
    logp_t, logp_0 = torch.tensor([-1.0, -2.0, -30.0, 0.5]), torch.tensor([-3.0, -2.0, 0.0, 0.5])
    task = torch.tensor([0, 1, 2, 2])
    alpha = 1 / (1 + np.exp(-np.array([-1.0, 0.5, 2.0])))[task.numpy()]
    ref = np.log(alpha * np.exp(logp_t.double().numpy()) + (1 - alpha) * np.exp(logp_0.numpy()))
    got = mixed.mix(task, logp_t, logp_0)
    np.testing.assert_allclose(got.detach().numpy(), ref, rtol=1e-6)
    penalty = float(mixed.penalty().detach())
    loss = mixed.posterior_loss(got, torch.tensor([1.0, 0.0, 1.0, 1.0]))
    assert math.isclose(
        float(loss.detach()), (penalty - (ref[0] + ref[2] + ref[3])) / 3, rel_tol=1e-6
    )
    with pytest.raises(ValueError, match="logp_theta and logp_0 must both have shape"):
        mixed.mix(task, logp_t, logp_0[:3])
    with pytest.raises(ValueError, match="task must have shape"):
        mixed.mix(task[:3], logp_t, logp_0)


def test_training_on_one_task_moves_only_its_alpha():
    torch.manual_seed(0)
    mixed = AdaptivePrior(gaussian_mlp(), n_tasks=T, alpha0=0.2, strength=0.05)
    g = torch.Generator().manual_seed(4)
    obs = torch.randn(64, OBS, generator=g)
    with torch.no_grad():
        expert = mixed.prior(obs)[:, :A] + 1.5  # the prior is far from the expert on task 0
    task = torch.zeros(64, dtype=torch.long)
    params = [p for p in mixed.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=0.05)
    for _ in range(150):
        opt.zero_grad()
        mixed.loss(obs, task, expert).backward()
        opt.step()
    alpha = mixed.alpha(torch.arange(T)).detach()
    assert float(alpha[0]) > 0.85, alpha
    torch.testing.assert_close(alpha[1:], torch.full((T - 1,), 0.2))  # only the penalty: stays


def test_mode_is_the_mean_of_the_component_with_the_higher_peak():
    mixed = AdaptivePrior(PairPolicy(), n_tasks=2, gaussian=GaussianNLL(layout="pair"))
    _moved(mixed.policy.mean)
    obs = torch.randn(10, OBS, generator=torch.Generator().manual_seed(8))
    task = torch.tensor([0, 1] * 5)
    with torch.no_grad():
        mean_t, mean_0 = mixed.policy(obs)[0], mixed.prior(obs)[0]
        mixed.alpha_logit.copy_(torch.tensor([2.0, -2.0]))  # same log std: the weight decides
    mode = mixed.mode(obs, task)
    torch.testing.assert_close(mode[0::2], mean_t[0::2])
    torch.testing.assert_close(mode[1::2], mean_0[1::2])
    torch.testing.assert_close(mixed(obs, task), mode)
    with torch.no_grad():  # a much narrower pi_theta wins even at alpha = 0.12
        mixed.policy.log_std.sub_(2.0)
    torch.testing.assert_close(mixed.mode(obs, task), mean_t)


def test_sample_picks_components_with_probability_alpha():
    policy = PairPolicy()
    mixed = AdaptivePrior(policy, n_tasks=2, gaussian=GaussianNLL(layout="pair"))
    with torch.no_grad():
        mixed.policy.mean.bias.add_(100.0)  # far apart: a draw tells its component
        mixed.policy.log_std.fill_(-3.0)
        mixed.alpha_logit.copy_(torch.tensor([math.log(0.3 / 0.7), 0.0]))
    obs = torch.zeros(20000, OBS)
    task = torch.tensor([0, 1]).repeat_interleave(10000)
    draws = mixed.sample(obs, task, generator=torch.Generator().manual_seed(5))
    from_theta = draws[:, 0] > 50.0
    assert abs(float(from_theta[:10000].float().mean()) - 0.3) < 0.02
    assert abs(float(from_theta[10000:].float().mean()) - 0.5) < 0.02
    with torch.no_grad():
        mean_theta = mixed.policy(obs[:1])[0][0]
    spread = draws[from_theta][:, 0] - mean_theta[0]
    assert abs(float(spread.std()) - math.exp(-3.0)) < 0.005


def test_loglik_of_the_mixture_for_importance_weights():
    mixed = _mixture()
    g = torch.Generator().manual_seed(6)
    states, actions = torch.randn(4, 5, OBS, generator=g), torch.randn(4, 5, A, generator=g)
    got = trajectory_log_likelihoods(
        lambda s, c, a: mixed.log_prob(s, c, a), states, actions, n_tasks=T
    )
    for c in range(T):
        task = torch.full((5,), c)
        for i in range(4):
            ref = mixed.log_prob(states[i], task, actions[i]).sum().detach()
            assert math.isclose(float(got[i, c]), float(ref), rel_tol=1e-5)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"alpha0 must be in \(0, 1\)"):
        AdaptivePrior(gaussian_mlp(), n_tasks=T, alpha0=1.0)
    with pytest.raises(ValueError, match="strength must be >= 0"):
        AdaptivePrior(gaussian_mlp(), n_tasks=T, strength=-1.0)
    mixed = AdaptivePrior(gaussian_mlp(), n_tasks=T)
    with pytest.raises(ValueError, match=r"task ids must be in \[0, 3\)"):
        mixed.log_prob(torch.zeros(2, OBS), torch.tensor([0, 3]), torch.zeros(2, A))
    with pytest.raises(ValueError, match=r"task must have shape \(2,\)"):
        mixed.log_prob(torch.zeros(2, OBS), torch.tensor([0]), torch.zeros(2, A))
