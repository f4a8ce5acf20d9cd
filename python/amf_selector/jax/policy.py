"""A plain-pytree JAX MLP Gaussian policy, behavioural cloning and the adaptive prior.

The policy maps an observation (state and task features) through a tanh MLP torso to the last
layer input ``h`` and a :func:`~amf_selector.jax.embeddings.dense_gaussian_head`
(``params = {"torso": [...], "head": {...}}``), so :class:`~amf_selector.jax.Embedder` embeds it
with ``Embedder(mlp_features)``.

Forgetting is held off by the adaptive prior (docs/design.md#forgetting-the-adaptive-prior):
the fine-tuned policy is
the mixture

    pi(a | s, c) = alpha(c) * pi_theta(a | s, c) + (1 - alpha(c)) * pi_0(a | s, c)

of the trainable policy ``pi_theta`` (initialised at the pre-trained parameters) and the frozen
pre-trained ``pi_0``, with one learned weight ``alpha(c) = sigmoid(alpha_logit[c])`` per task,
trained with ``theta`` by maximum likelihood on the demonstrations and penalised toward its prior
``alpha_0`` by ``strength * sum_c (alpha_logit[c] - logit(alpha_0))**2`` (a log prior added to the
summed log-likelihood). A task that is never
demonstrated keeps ``alpha(c) = alpha_0 < 1/2`` and acts with ``pi_0``; a demonstrated task whose
demonstrations ``pi_theta`` explains better than ``pi_0`` moves ``alpha(c)`` toward 1.

The deterministic action of the mixture (:func:`mixture_mode`) is the mean of the component
with the higher density at its own mean, ``argmax_k w_k / prod_i sigma_k,i``: a close
approximation of the mixture's mode when the components are far apart, and exactly ``pi_0``'s
mean for untouched tasks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from .embeddings import dense_gaussian_head, gaussian_nll, init_dense_gaussian_head

__all__ = [
    "AdaptivePrior",
    "adam_init",
    "adam_update",
    "bc_loss",
    "init_mlp_policy",
    "make_trainer",
    "mixture_alpha",
    "mixture_log_prob",
    "mixture_loss",
    "mixture_mode",
    "mixture_sample",
    "mlp_features",
    "policy_log_prob",
    "policy_mean_log_std",
]

Params = Any


def init_mlp_policy(
    key: jax.Array,
    obs_dim: int,
    n_actions: int,
    hidden: Sequence[int] = (64, 64),
    *,
    init_log_std: float = -1.0,
    state_dependent_std: bool = False,
) -> dict[str, Any]:
    """Initialise an MLP Gaussian policy.

    Parameters
    ----------
    key : jax.Array
        PRNG key.
    obs_dim : int
        Observation size.
    n_actions : int
        Action dimension A.
    hidden : sequence of int, optional
        Widths of the tanh hidden layers; the last is the size H of ``h``.
    init_log_std : float, optional
        Initial log standard deviation of the head.
    state_dependent_std : bool, optional
        Whether the log std is a dense layer of ``h`` (default: a learned vector).

    Returns
    -------
    dict
        ``{"torso": [{"kernel", "bias"}, ...], "head": {"mean": ..., "log_std": ...}}``.
    """
    keys = jax.random.split(key, len(hidden) + 1)
    torso = []
    width = obs_dim
    for k, out in zip(keys[:-1], hidden, strict=True):
        torso.append(
            {
                "kernel": jax.random.normal(k, (width, out), jnp.float32) / math.sqrt(width),
                "bias": jnp.zeros((out,), jnp.float32),
            }
        )
        width = out
    head = init_dense_gaussian_head(
        keys[-1],
        width,
        n_actions,
        state_dependent_std=state_dependent_std,
        init_log_std=init_log_std,
    )
    return {"torso": torso, "head": head}


def mlp_features(params: Params, obs: jax.Array) -> jax.Array:
    """Apply the torso: the last-layer inputs ``h`` of shape (..., H)."""
    h = obs
    for layer in params["torso"]:
        h = jnp.tanh(h @ layer["kernel"] + layer["bias"])
    return h


def policy_mean_log_std(params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean and log std of the policy at ``obs`` (shape (..., obs_dim))."""
    return dense_gaussian_head(params["head"], mlp_features(params, obs))


def policy_log_prob(params: Params, obs: jax.Array, action: jax.Array) -> jax.Array:
    """``log pi(a | obs)`` of the policy, summed over action dimensions, shape (...)."""
    mean, log_std = policy_mean_log_std(params, obs)
    return -gaussian_nll(mean, log_std, action)


def bc_loss(params: Params, obs: jax.Array, actions: jax.Array, mask: jax.Array) -> jax.Array:
    """Masked mean negative log-likelihood of demonstrated actions (behavioural cloning)."""
    nll = -policy_log_prob(params, obs, actions)
    return jnp.sum(nll * mask) / jnp.maximum(jnp.sum(mask), 1.0)


# ----------------------------------------------------------------------------------------------
# The adaptive prior


@dataclass(frozen=True)
class AdaptivePrior:
    """Hyperparameters of the adaptive prior.

    Attributes
    ----------
    alpha0 : float
        Prior weight of ``pi_theta`` for every task, in (0, 1); below 1/2 untouched tasks act
        with ``pi_0`` (default 0.2).
    strength : float
        Penalty ``strength * sum_c (alpha_logit[c] - logit(alpha0))**2`` (default 0.05).
    """

    alpha0: float = 0.2
    strength: float = 0.05

    def __post_init__(self) -> None:
        """Check the ranges."""
        if not 0.0 < self.alpha0 < 1.0:
            raise ValueError(f"alpha0 must be in (0, 1); got {self.alpha0}")
        if self.strength < 0.0:
            raise ValueError(f"strength must be >= 0; got {self.strength}")

    @property
    def logit0(self) -> float:
        """``logit(alpha0)``."""
        return math.log(self.alpha0 / (1.0 - self.alpha0))

    def init_logits(self, n_tasks: int) -> jax.Array:
        """Return the initial ``alpha_logit``: ``logit(alpha0)`` for each task."""
        return jnp.full((n_tasks,), self.logit0, jnp.float32)


def mixture_alpha(alpha_logit: jax.Array, task: jax.Array) -> jax.Array:
    """``alpha(c) = sigmoid(alpha_logit[c])``, strictly inside (0, 1)."""
    return jax.nn.sigmoid(alpha_logit[task])


def mixture_log_prob(
    theta: Params,
    prior: Params,
    alpha_logit: jax.Array,
    obs: jax.Array,
    task: jax.Array,
    action: jax.Array,
) -> jax.Array:
    """``log(alpha(c) pi_theta(a|s,c) + (1 - alpha(c)) pi_0(a|s,c))`` in log space."""
    logit = alpha_logit[task]
    log_a, log_1ma = jax.nn.log_sigmoid(logit), jax.nn.log_sigmoid(-logit)
    return jnp.logaddexp(
        log_a + policy_log_prob(theta, obs, action),
        log_1ma + policy_log_prob(prior, obs, action),
    )


def mixture_loss(
    trainable: Params,
    prior: Params,
    obs: jax.Array,
    actions: jax.Array,
    tasks: jax.Array,
    mask: jax.Array,
    logit0: float,
    strength: float,
) -> jax.Array:
    """Negative log posterior of the mixture per demonstrated row.

    ``(strength * sum_c (alpha_logit[c] - logit0)**2 - sum_rows log pi(a | s, c)) / rows``:
    the summed mixture log-likelihood of the masked rows plus a Gaussian log prior on each
    logit (``strength`` = 1 / (2 * prior variance)), divided by the number of rows so that the
    learning rate does not depend on the data size. ``trainable = {"theta": policy params,
    "alpha_logit": f32[T]}``; ``prior`` is frozen.
    """
    logp = mixture_log_prob(
        trainable["theta"], prior, trainable["alpha_logit"], obs, tasks, actions
    )
    rows = jnp.maximum(jnp.sum(mask), 1.0)
    penalty = strength * jnp.sum((trainable["alpha_logit"] - logit0) ** 2)
    return (penalty - jnp.sum(logp * mask)) / rows


def mixture_mode(
    theta: Params, prior: Params, alpha_logit: jax.Array, obs: jax.Array, task: jax.Array
) -> jax.Array:
    """Deterministic action: the mean of the component with the larger peak density."""
    mean_t, ls_t = policy_mean_log_std(theta, obs)
    mean_0, ls_0 = policy_mean_log_std(prior, obs)
    logit = alpha_logit[task]
    peak_t = jax.nn.log_sigmoid(logit) - jnp.sum(ls_t, axis=-1)
    peak_0 = jax.nn.log_sigmoid(-logit) - jnp.sum(ls_0, axis=-1)
    return jnp.where((peak_t >= peak_0)[..., None], mean_t, mean_0)


def mixture_sample(
    key: jax.Array,
    theta: Params,
    prior: Params,
    alpha_logit: jax.Array,
    obs: jax.Array,
    task: jax.Array,
) -> jax.Array:
    """One action drawn from the mixture (component, then Gaussian) for one observation."""
    k_comp, k_eps = jax.random.split(key)
    use_theta = jax.random.uniform(k_comp) < mixture_alpha(alpha_logit, task)
    mean_t, ls_t = policy_mean_log_std(theta, obs)
    mean_0, ls_0 = policy_mean_log_std(prior, obs)
    mean = jnp.where(use_theta, mean_t, mean_0)
    log_std = jnp.where(use_theta, ls_t, ls_0)
    return mean + jnp.exp(log_std) * jax.random.normal(k_eps, mean.shape)


# ----------------------------------------------------------------------------------------------
# Optimisation


def adam_init(params: Params) -> dict[str, Any]:
    """Adam state: zero moments and step 0."""
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    return {"m": zeros, "v": zeros, "step": jnp.zeros((), jnp.int32)}


def adam_update(
    params: Params,
    grads: Params,
    state: dict[str, Any],
    lr: float | Params,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
) -> tuple[Params, dict[str, Any]]:
    """One Adam step (Kingma and Ba) on a pytree.

    ``lr`` is a float or a pytree of floats with the structure of ``params``.
    """
    if not isinstance(lr, int | float):
        lrs = lr
    else:
        lrs = jax.tree_util.tree_map(lambda _: lr, params)
    step = state["step"] + 1
    m = jax.tree_util.tree_map(lambda m, g: b1 * m + (1 - b1) * g, state["m"], grads)
    v = jax.tree_util.tree_map(lambda v, g: b2 * v + (1 - b2) * g * g, state["v"], grads)
    c1 = 1 - b1 ** step.astype(jnp.float32)
    c2 = 1 - b2 ** step.astype(jnp.float32)
    new = jax.tree_util.tree_map(
        lambda p, m, v, r: p - r * (m / c1) / (jnp.sqrt(v / c2) + eps), params, m, v, lrs
    )
    return new, {"m": m, "v": v, "step": step}


def make_trainer(
    loss_fn: Callable[..., jax.Array],
    *,
    steps: int,
    lr: float,
    lr_overrides: dict[str, float] | None = None,
    project: Callable[[Params], Params] | None = None,
) -> Callable[..., tuple[Params, jax.Array]]:
    """Return ``train(params, *data) -> (params, losses)``: ``steps`` full-batch Adam steps.

    The loop runs inside one jitted ``lax.scan`` (one dispatch per call); Adam restarts at
    each call. ``lr_overrides`` maps top-level keys of a dict ``params`` to their own learning
    rate (e.g. a faster one for ``alpha_logit``). ``project`` is applied after every step
    (e.g. a floor on the log std).
    """
    grad_fn = jax.value_and_grad(loss_fn)
    overrides = dict(lr_overrides or {})

    def rates(params: Params) -> Params:
        if not overrides:
            return lr
        out = {}
        for k, v in params.items():
            rate = overrides.get(k, lr)
            out[k] = jax.tree_util.tree_map(lambda _, r=rate: r, v)
        return out

    def train(params: Params, *data: Any) -> tuple[Params, jax.Array]:
        def step(carry: tuple[Params, Any], _: Any) -> tuple[tuple[Params, Any], jax.Array]:
            p, opt = carry
            loss, grads = grad_fn(p, *data)
            p, opt = adam_update(p, grads, opt, rates(p))
            if project is not None:
                p = project(p)
            return (p, opt), loss

        (params, _), losses = jax.lax.scan(step, (params, adam_init(params)), None, length=steps)
        return params, losses

    return jax.jit(train)
