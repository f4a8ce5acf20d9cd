"""The JAX MLP policy and the adaptive prior pi = alpha(c) pi_theta + (1 - alpha(c)) pi_0."""

from __future__ import annotations

import math

import numpy as np
import pytest

jax = pytest.importorskip("jax")
jnp = jax.numpy

from amf_selector.jax.policy import (  # noqa: E402
    AdaptivePrior,
    adam_init,
    adam_update,
    bc_loss,
    init_mlp_policy,
    make_trainer,
    mixture_alpha,
    mixture_log_prob,
    mixture_loss,
    mixture_mode,
    mixture_sample,
    policy_log_prob,
    policy_mean_log_std,
)

OBS, A, T = 5, 2, 4


@pytest.fixture(scope="module")
def policies() -> tuple[dict, dict]:
    theta = init_mlp_policy(jax.random.key(0), OBS, A, (8,), init_log_std=-0.5)
    prior = init_mlp_policy(jax.random.key(1), OBS, A, (8,), init_log_std=-0.2)
    theta["head"]["mean"]["kernel"] = jax.random.normal(jax.random.key(2), (8, A))
    return theta, prior


def _gauss_logpdf(a: np.ndarray, mean: np.ndarray, log_std: np.ndarray) -> np.ndarray:
    z = (a - mean) / np.exp(log_std)
    return np.sum(-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def test_alpha_is_strictly_inside_the_unit_interval():
    logits = jnp.array([-30.0, -3.0, 0.0, 3.0, 15.0], jnp.float32)
    alpha = np.asarray(mixture_alpha(logits, jnp.arange(5)))
    assert np.all(alpha > 0.0) and np.all(alpha < 1.0)
    np.testing.assert_allclose(alpha[2], 0.5)
    prior = AdaptivePrior(alpha0=0.2, strength=1.0)
    np.testing.assert_allclose(
        np.asarray(mixture_alpha(prior.init_logits(T), jnp.arange(T))), 0.2, rtol=1e-6
    )
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="alpha0"):
            AdaptivePrior(alpha0=bad)
    with pytest.raises(ValueError, match="strength"):
        AdaptivePrior(strength=-1.0)


def test_mixture_log_prob_is_the_log_of_the_mixture_density(policies):
    theta, prior = policies
    obs = jax.random.normal(jax.random.key(3), (7, OBS))
    actions = jax.random.normal(jax.random.key(4), (7, A))
    tasks = jnp.array([0, 1, 2, 3, 0, 1, 2])
    logits = jnp.array([-1.0, 0.0, 2.0, -4.0])
    got = np.asarray(mixture_log_prob(theta, prior, logits, obs, tasks, actions), np.float64)
    mt, lt = (np.asarray(x, np.float64) for x in policy_mean_log_std(theta, obs))
    m0, l0 = (np.asarray(x, np.float64) for x in policy_mean_log_std(prior, obs))
    a = np.asarray(actions, np.float64)
    alpha = 1 / (1 + np.exp(-np.asarray(logits, np.float64)[np.asarray(tasks)]))
    want = np.log(
        alpha * np.exp(_gauss_logpdf(a, mt, lt)) + (1 - alpha) * np.exp(_gauss_logpdf(a, m0, l0))
    )
    np.testing.assert_allclose(got, want, rtol=1e-5)
    # The extremes are each component alone, and stay finite far in the tails.
    only_theta = mixture_log_prob(theta, prior, jnp.full(T, 1e4), obs, tasks, actions)
    np.testing.assert_allclose(only_theta, policy_log_prob(theta, obs, actions), rtol=1e-5)
    only_prior = mixture_log_prob(theta, prior, jnp.full(T, -1e4), obs, tasks, actions)
    np.testing.assert_allclose(only_prior, policy_log_prob(prior, obs, actions), rtol=1e-5)
    far = mixture_log_prob(theta, prior, logits, obs, tasks, actions + 1e3)
    assert np.all(np.isfinite(np.asarray(far)))


def test_mixture_mode_and_sample_follow_alpha(policies):
    theta, prior = policies
    prior_same_std = jax.tree_util.tree_map(lambda x: x, prior)
    prior_same_std["head"]["log_std"]["bias"] = theta["head"]["log_std"]["bias"]
    obs = jax.random.normal(jax.random.key(5), (OBS,))
    mean_t, _ = policy_mean_log_std(theta, obs)
    mean_0, _ = policy_mean_log_std(prior_same_std, obs)
    logits = jnp.array([-2.0, 2.0, 0.0, 0.0])
    np.testing.assert_allclose(mixture_mode(theta, prior_same_std, logits, obs, 0), mean_0)
    np.testing.assert_allclose(mixture_mode(theta, prior_same_std, logits, obs, 1), mean_t)
    keys = jax.random.split(jax.random.key(6), 4000)
    draws = jax.vmap(lambda k: mixture_sample(k, theta, prior_same_std, logits, obs, 1))(keys)
    near_theta = np.linalg.norm(np.asarray(draws - mean_t), axis=1) < np.linalg.norm(
        np.asarray(draws - mean_0), axis=1
    )
    alpha = 1 / (1 + math.exp(-2.0))
    assert abs(near_theta.mean() - alpha) < 0.06


def test_data_moves_alpha_only_of_demonstrated_tasks(policies):
    """At theta = pi_0 the data gradient of alpha is 0; fitting task 1 raises alpha(1) only."""
    _, prior = policies
    cfg = AdaptivePrior(alpha0=0.2, strength=1.0)
    obs = jax.random.normal(jax.random.key(7), (64, OBS))
    target = jnp.stack([jnp.sin(obs[:, 0]), jnp.cos(obs[:, 1])], axis=1)  # pi_0 cannot do this
    tasks = jnp.ones(64, jnp.int32)
    mask = jnp.ones(64)
    trainable = {"theta": prior, "alpha_logit": cfg.init_logits(T)}

    def loss(p, obs, actions, tasks, mask):
        return mixture_loss(p, prior, obs, actions, tasks, mask, cfg.logit0, cfg.strength)

    grads = jax.grad(loss)(trainable, obs, target, tasks, mask)
    np.testing.assert_allclose(grads["alpha_logit"], 0.0, atol=1e-6)
    train = make_trainer(loss, steps=300, lr=3e-3, lr_overrides={"alpha_logit": 0.05})
    trained, losses = train(trainable, obs, target, tasks, mask)
    assert float(losses[-1]) < float(losses[0])
    alpha = np.asarray(mixture_alpha(trained["alpha_logit"], jnp.arange(T)))
    assert alpha[1] > 0.8  # from 0.2: pi_theta explains task 1's data, pi_0 does not
    np.testing.assert_allclose(alpha[[0, 2, 3]], 0.2, rtol=1e-5)  # untouched: the prior
    # pi_0 itself is frozen: it is not part of what was trained.
    assert trained["theta"] is not prior


def test_penalty_pulls_alpha_toward_the_prior(policies):
    theta, prior = policies
    cfg = AdaptivePrior(alpha0=0.3, strength=2.0)
    obs = jnp.zeros((4, OBS))
    mask = jnp.zeros(4)  # no data: only the penalty
    logits = jnp.array([cfg.logit0 + 1.0, cfg.logit0, cfg.logit0 - 2.0, cfg.logit0])
    p = {"theta": theta, "alpha_logit": logits}
    grads = jax.grad(mixture_loss)(
        p, prior, obs, jnp.zeros((4, A)), jnp.zeros(4, jnp.int32), mask, cfg.logit0, cfg.strength
    )
    # d/dl strength * (l - l0)^2 / max(rows, 1) with rows = 0 -> 1.
    np.testing.assert_allclose(grads["alpha_logit"], 2 * cfg.strength * (logits - cfg.logit0))


def test_behavioural_cloning_fits_and_adam_moves_downhill():
    params = init_mlp_policy(jax.random.key(8), OBS, A, (16, 16))
    obs = jax.random.normal(jax.random.key(9), (128, OBS))
    actions = jnp.tanh(obs[:, :A] - obs[:, A : 2 * A])
    mask = jnp.ones(128)
    train = make_trainer(bc_loss, steps=400, lr=1e-2)
    fitted, losses = train(params, obs, actions, mask)
    mean, _ = policy_mean_log_std(fitted, obs)
    assert float(jnp.mean((mean - actions) ** 2)) < 0.02
    assert float(losses[-1]) < float(losses[0]) - 1.0
    state = adam_init({"x": jnp.array(1.0)})
    new, state = adam_update({"x": jnp.array(1.0)}, {"x": jnp.array(2.0)}, state, 0.1)
    np.testing.assert_allclose(new["x"], 0.9, rtol=1e-5)  # first Adam step = lr * sign(g)
    assert int(state["step"]) == 1
