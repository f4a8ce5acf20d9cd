"""Per-state embeddings of JAX policies for AMF-NN: loss gradients w.r.t. the last layer.

AMF-NN uses the kernel ``k(x, x') = prior_var * phi(x) . phi(x')`` where ``phi(x)`` is the
gradient of the behavioural-cloning loss at state ``x`` w.r.t. the parameters of the policy's
last layer (docs/design.md#embeddings-amf-nn). This module computes ``phi`` for a batch of states:

* a **closed form** for the dense Gaussian head of :func:`dense_gaussian_head` (a mean layer
  ``mu = h @ W + b`` and a log standard deviation that is either a dense layer of ``h`` or a
  state-independent vector), and
* a generic **vmap(grad)** path for any head ``head(head_params, h) -> (mean, log_std)``,
  which equals per-sample :func:`jax.grad` and, for the dense Gaussian head, the closed form.

Three labels are offered, because the squared-error gradient at the policy's own prediction is
zero (the pitfall of docs/design.md#embeddings-amf-nn):

``"expected"`` (the default)
    The deterministic Fisher form: for each output unit i the mean coefficient ``1 / sigma_i``
    and the log-std coefficient ``sqrt(2)``. Its squared norm is the expected squared norm of
    the negative log-likelihood gradient under the policy's own actions. No randomness, so
    embeddings are reproducible across rounds and chunkings.
``"sampled"``
    One hallucinated action ``a = mu + sigma * eps`` per state with ``eps ~ N(0, I)`` drawn from
    ``fold_in(key, row)`` (the row index is global, so the result does not depend on chunking),
    as BADGE does for classifiers.
``"demo"``
    The demonstrated action, where one exists (conditioning rows of demonstrations).

Alternatives to the loss gradient: ``embedding="features"`` (the last-layer input ``h``) and
``embedding="output_gradient"`` (the gradient of the loss w.r.t. the head's outputs
``(mean, log_std)``, dimension ``2 A``).

Layout of a loss-gradient embedding: the gradient pytree of the head parameters flattened by
:func:`jax.flatten_util.ravel_pytree` (leaves in :func:`jax.tree_util.tree_flatten` order, i.e.
dict keys sorted; each leaf in row-major order). For the dense Gaussian head that is
``[log_std.bias, log_std.kernel, mean.bias, mean.kernel]`` (``log_std.kernel`` only when the
log std depends on the state). The kernel is invariant to this order; it only matters when
comparing with other tools.

:func:`write_embeddings` writes a large batch chunk by chunk into a caller-owned numpy array,
typically a writable view of shared memory loaned by :meth:`amf_selector.Client.loan`: each
chunk is computed on the device, transferred to the host once and copied into its rows, so no
second full-size copy of the batch ever exists.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

__all__ = [
    "EMBEDDINGS",
    "LABELS",
    "Embedder",
    "closed_form_embeddings",
    "dense_gaussian_head",
    "embedding_dim",
    "gaussian_nll",
    "init_dense_gaussian_head",
    "output_gradient_embeddings",
    "vmap_grad_embeddings",
    "write_embeddings",
]

Label = Literal["expected", "sampled", "demo"]
EmbeddingKind = Literal["loss_gradient", "features", "output_gradient"]
#: Labels of a loss-gradient embedding.
LABELS: tuple[str, ...] = ("expected", "sampled", "demo")
#: Kinds of embedding.
EMBEDDINGS: tuple[str, ...] = ("loss_gradient", "features", "output_gradient")

HeadFn = Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]]
_SQRT2 = math.sqrt(2.0)


# ----------------------------------------------------------------------------------------------
# The dense Gaussian head


def init_dense_gaussian_head(
    key: jax.Array,
    n_features: int,
    n_actions: int,
    *,
    state_dependent_std: bool = False,
    init_log_std: float = -1.0,
    scale: float = 0.01,
) -> dict[str, dict[str, jax.Array]]:
    """Initialise the parameters of :func:`dense_gaussian_head`.

    Parameters
    ----------
    key : jax.Array
        PRNG key.
    n_features : int
        Size H of the last-layer input ``h``.
    n_actions : int
        Action dimension A.
    state_dependent_std : bool, optional
        Whether ``log_std`` is a dense layer of ``h`` (``{"kernel", "bias"}``) or a learned
        state-independent vector (``{"bias"}`` only, the default).
    init_log_std : float, optional
        Initial log standard deviation.
    scale : float, optional
        Standard deviation of the initial kernels.

    Returns
    -------
    dict
        ``{"mean": {"kernel": f32[H, A], "bias": f32[A]}, "log_std": {...}}``, the flax
        ``nn.Dense`` naming, so a flax head plugs in unchanged.
    """
    k_mean, k_std = jax.random.split(key)
    head = {
        "mean": {
            "kernel": scale * jax.random.normal(k_mean, (n_features, n_actions), jnp.float32),
            "bias": jnp.zeros((n_actions,), jnp.float32),
        },
        "log_std": {"bias": jnp.full((n_actions,), init_log_std, jnp.float32)},
    }
    if state_dependent_std:
        head["log_std"]["kernel"] = scale * jax.random.normal(
            k_std, (n_features, n_actions), jnp.float32
        )
    return head


def dense_gaussian_head(head: Any, h: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Return the mean and log standard deviation of the dense Gaussian head.

    ``mean = h @ head["mean"]["kernel"] + head["mean"]["bias"]`` and ``log_std = h @
    head["log_std"]["kernel"] + head["log_std"]["bias"]`` (without the kernel term when the
    head has no ``log_std.kernel``).

    Parameters
    ----------
    head : dict
        Parameters as made by :func:`init_dense_gaussian_head`.
    h : jax.Array, shape (..., H)
        Last-layer input(s).

    Returns
    -------
    mean, log_std : jax.Array, shape (..., A)
    """
    mean = h @ head["mean"]["kernel"] + head["mean"]["bias"]
    log_std_params = head["log_std"]
    log_std = jnp.broadcast_to(log_std_params["bias"], mean.shape)
    if "kernel" in log_std_params:
        log_std = log_std + h @ log_std_params["kernel"]
    return mean, log_std


def gaussian_nll(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Negative log-likelihood of ``action`` under ``N(mean, exp(log_std)**2)``, summed over A.

    The constant ``A/2 log(2 pi)`` is included, so ``-gaussian_nll`` is ``log pi(a | s)``.
    """
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(0.5 * z * z + log_std + 0.5 * math.log(2.0 * math.pi), axis=-1)


def embedding_dim(head: Any) -> int:
    """Dimension of the loss-gradient embedding of a head: its number of parameters."""
    return int(sum(np.size(leaf) for leaf in jax.tree_util.tree_leaves(head)))


# ----------------------------------------------------------------------------------------------
# Labels and coefficients


def _row_noise(key: jax.Array, rows: jax.Array, n_actions: int) -> jax.Array:
    """``eps[i] ~ N(0, I_A)`` from ``fold_in(key, rows[i])``: independent of chunking."""
    return jax.vmap(lambda r: jax.random.normal(jax.random.fold_in(key, r), (n_actions,)))(rows)


def _labels(
    mean: jax.Array,
    log_std: jax.Array,
    label: str,
    actions: jax.Array | None,
    key: jax.Array | None,
    row_offset: jax.Array | int,
) -> jax.Array:
    """Return the action labels (stop-gradient) of ``sampled`` / ``demo`` embeddings."""
    if label == "demo":
        if actions is None:
            raise ValueError("label='demo' needs actions: f32[n, A], the demonstrated actions")
        return jax.lax.stop_gradient(jnp.asarray(actions, mean.dtype))
    if label == "sampled":
        if key is None:
            raise ValueError("label='sampled' needs key: a jax PRNG key (jax.random.key(seed))")
        rows = jnp.arange(mean.shape[0]) + row_offset
        eps = _row_noise(key, rows, mean.shape[-1])
        return jax.lax.stop_gradient(mean + jnp.exp(log_std) * eps)
    raise ValueError(f"label must be one of {LABELS}; got {label!r}")


def _output_coefficients(
    mean: jax.Array,
    log_std: jax.Array,
    label: str,
    actions: jax.Array | None,
    key: jax.Array | None,
    row_offset: jax.Array | int,
) -> tuple[jax.Array, jax.Array]:
    """Gradient of the NLL w.r.t. (mean, log_std), or the Fisher coefficients for ``expected``.

    For a label a: ``d/d mean = -(a - mean) / sigma**2`` and ``d/d log_std = 1 - z**2`` with
    ``z = (a - mean) / sigma``. ``expected``: ``1 / sigma`` and ``sqrt(2)``, the square roots of
    the Fisher information of a Gaussian in (mean, log_std).
    """
    inv_std = jnp.exp(-log_std)
    if label == "expected":
        return inv_std, jnp.full_like(log_std, _SQRT2)
    a = _labels(mean, log_std, label, actions, key, row_offset)
    z = (a - mean) * inv_std
    return -z * inv_std, 1.0 - z * z


# ----------------------------------------------------------------------------------------------
# Closed form and generic paths


def _check_label(label: str) -> None:
    if label not in LABELS:
        raise ValueError(f"label must be one of {LABELS}; got {label!r}")


def closed_form_embeddings(
    head: Any,
    h: jax.Array,
    *,
    label: str = "expected",
    actions: jax.Array | None = None,
    key: jax.Array | None = None,
    row_offset: jax.Array | int = 0,
) -> jax.Array:
    """Loss-gradient embeddings of the dense Gaussian head in closed form.

    For output unit i with coefficients ``g_i`` (mean) and ``l_i`` (log std) from the label
    (see the module docstring), the gradient w.r.t. ``mean.kernel[:, i]`` is ``g_i * h``, w.r.t.
    ``mean.bias[i]`` is ``g_i``, and likewise for the log std with ``l_i``.

    Parameters
    ----------
    head : dict
        Parameters of :func:`dense_gaussian_head`.
    h : jax.Array, shape (n, H)
        Last-layer inputs of n states.
    label : {"expected", "sampled", "demo"}, optional
        Which label the gradient is taken at (default ``"expected"``).
    actions : jax.Array, shape (n, A), optional
        Demonstrated actions (``label="demo"``).
    key : jax.Array, optional
        PRNG key (``label="sampled"``); row i uses ``fold_in(key, row_offset + i)``.
    row_offset : int, optional
        Global index of row 0 (chunked computation).

    Returns
    -------
    jax.Array, shape (n, d)
        ``d = embedding_dim(head)``, in the :func:`ravel_pytree` order of ``head``.
    """
    _check_label(label)
    mean, log_std = dense_gaussian_head(head, h)
    g_mean, g_std = _output_coefficients(mean, log_std, label, actions, key, row_offset)
    n = h.shape[0]
    outer = jax.vmap(lambda u, c: jnp.outer(u, c).reshape(-1))
    parts = [g_std]  # log_std.bias
    if "kernel" in head["log_std"]:
        parts.append(outer(h, g_std))  # log_std.kernel
    parts += [g_mean, outer(h, g_mean)]  # mean.bias, mean.kernel
    return jnp.concatenate([p.reshape(n, -1) for p in parts], axis=1)


def vmap_grad_embeddings(
    head_fn: HeadFn,
    head: Any,
    h: jax.Array,
    *,
    label: str = "expected",
    actions: jax.Array | None = None,
    key: jax.Array | None = None,
    row_offset: jax.Array | int = 0,
) -> jax.Array:
    """Loss-gradient embeddings of any head by ``vmap(grad)``.

    For ``sampled`` and ``demo`` labels this is exactly the per-sample gradient of
    :func:`gaussian_nll` w.r.t. the head parameters, raveled. For ``expected`` it is the
    vector-Jacobian product of the head's outputs with the Fisher coefficients
    ``(1 / sigma, sqrt(2))``, i.e. ``sum_i J_mean_i / sigma_i + sqrt(2) J_log_std_i``; for heads
    whose output units have disjoint parameters (a dense layer) that is the Fisher form of the
    closed form, and for others a deterministic stand-in with the same scaling.

    Parameters
    ----------
    head_fn : callable
        ``head_fn(head_params, h) -> (mean, log_std)`` for ONE state (``h`` of shape (H,)).
    head : pytree
        The head parameters (the gradient is taken w.r.t. all their leaves).
    h : jax.Array, shape (n, H)
        Last-layer inputs (any shape per state the head accepts, stacked on axis 0).
    label, actions, key, row_offset
        As in :func:`closed_form_embeddings`.

    Returns
    -------
    jax.Array, shape (n, d)
        ``d`` = number of head parameters, in :func:`ravel_pytree` order.
    """
    _check_label(label)
    mean, log_std = jax.vmap(head_fn, in_axes=(None, 0))(head, h)
    g_mean, g_std = _output_coefficients(mean, log_std, label, actions, key, row_offset)
    g_mean, g_std = jax.lax.stop_gradient(g_mean), jax.lax.stop_gradient(g_std)

    def one(hi: jax.Array, gm: jax.Array, gs: jax.Array) -> jax.Array:
        # d/dtheta of <gm, mean(theta)> + <gs, log_std(theta)> = the NLL gradient at the label
        # (gm, gs are the NLL's output gradients) or the Fisher vjp for "expected".
        def scalar(p: Any) -> jax.Array:
            m, s = head_fn(p, hi)
            return jnp.vdot(gm, m) + jnp.vdot(gs, s)

        return ravel_pytree(jax.grad(scalar)(head))[0]

    return jax.vmap(one)(h, g_mean, g_std)


def output_gradient_embeddings(
    head_fn: HeadFn,
    head: Any,
    h: jax.Array,
    *,
    label: str = "expected",
    actions: jax.Array | None = None,
    key: jax.Array | None = None,
    row_offset: jax.Array | int = 0,
) -> jax.Array:
    """Gradient of the NLL w.r.t. the head's outputs ``[mean, log_std]``, shape (n, 2 A).

    ``expected`` gives the Fisher coefficients ``[1 / sigma, sqrt(2)]``.
    """
    _check_label(label)
    mean, log_std = jax.vmap(head_fn, in_axes=(None, 0))(head, h)
    g_mean, g_std = _output_coefficients(mean, log_std, label, actions, key, row_offset)
    return jnp.concatenate([g_mean, g_std], axis=1)


# ----------------------------------------------------------------------------------------------
# The embedder of a whole policy


class Embedder:
    """Per-state embeddings of a policy ``obs -> features -> head``, jitted once.

    Parameters
    ----------
    features : callable
        ``features(params, obs) -> h``: the policy's torso on a batch, ``obs`` of shape
        (n, ...) to ``h`` of shape (n, H). Everything before the last layer.
    head_params : callable, optional
        ``head_params(params) -> head``: the last layer's parameters inside ``params``
        (default ``params["head"]``).
    head : callable, optional
        ``head(head, h) -> (mean, log_std)`` for one state (default
        :func:`dense_gaussian_head`).
    embedding : {"loss_gradient", "features", "output_gradient"}, optional
        What to embed (default the loss gradient w.r.t. the last layer).
    label : {"expected", "sampled", "demo"}, optional
        Label of the loss (default ``"expected"``, deterministic).
    method : {"auto", "closed_form", "vmap_grad"}, optional
        ``auto`` uses the closed form for :func:`dense_gaussian_head`, ``vmap_grad`` otherwise.
    chunk_rows : int, optional
        Rows per device computation in :meth:`write` (default 4096). Every chunk has this size
        (the last one is padded), so the function compiles once.

    Examples
    --------
    >>> embedder = Embedder(lambda p, x: mlp_torso(p["torso"], x))  # doctest: +SKIP
    >>> phi = embedder(params, obs)                   # jax.Array f32[n, d]
    >>> embedder.write(params, obs, out=req.targets)  # into a loaned shared-memory view
    """

    def __init__(
        self,
        features: Callable[[Any, jax.Array], jax.Array],
        *,
        head_params: Callable[[Any], Any] | None = None,
        head: HeadFn = dense_gaussian_head,
        embedding: str = "loss_gradient",
        label: str = "expected",
        method: str = "auto",
        chunk_rows: int = 4096,
    ) -> None:
        if embedding not in EMBEDDINGS:
            raise ValueError(f"embedding must be one of {EMBEDDINGS}; got {embedding!r}")
        _check_label(label)
        if method not in ("auto", "closed_form", "vmap_grad"):
            raise ValueError(f"method must be auto, closed_form or vmap_grad; got {method!r}")
        if method == "closed_form" and head is not dense_gaussian_head:
            raise ValueError("method='closed_form' needs head=dense_gaussian_head")
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be >= 1; got {chunk_rows}")
        self.features = features
        self.head_params = head_params or (lambda params: params["head"])
        self.head = head
        self.embedding = embedding
        self.label = label
        if method == "auto":
            method = "closed_form" if head is dense_gaussian_head else "vmap_grad"
        self.method = method
        self.chunk_rows = int(chunk_rows)
        self._jitted = jax.jit(self._embed)

    def _embed(
        self,
        params: Any,
        obs: jax.Array,
        actions: jax.Array | None,
        key: jax.Array | None,
        row_offset: jax.Array | int,
    ) -> jax.Array:
        h = self.features(params, obs)
        if self.embedding == "features":
            return h.reshape(h.shape[0], -1).astype(jnp.float32)
        head = self.head_params(params)
        kwargs = {"label": self.label, "actions": actions, "key": key, "row_offset": row_offset}
        if self.embedding == "output_gradient":
            out = output_gradient_embeddings(self.head, head, h, **kwargs)
        elif self.method == "closed_form":
            out = closed_form_embeddings(head, h, **kwargs)
        else:
            out = vmap_grad_embeddings(self.head, head, h, **kwargs)
        return out.astype(jnp.float32)

    def __call__(
        self,
        params: Any,
        obs: Any,
        *,
        actions: Any = None,
        key: jax.Array | None = None,
        row_offset: int = 0,
    ) -> jax.Array:
        """Embed a batch of observations (jitted; one compile per input shape).

        Parameters
        ----------
        params : pytree
            The policy parameters.
        obs : array_like, shape (n, ...)
            Policy inputs (states with their task features).
        actions : array_like, shape (n, A), optional
            Demonstrated actions (``label="demo"``).
        key : jax.Array, optional
            PRNG key (``label="sampled"``).
        row_offset : int, optional
            Global index of row 0 (``sampled`` noise is drawn per global row).

        Returns
        -------
        jax.Array, shape (n, d), float32
        """
        return self._jitted(params, obs, actions, key, jnp.int32(row_offset))

    def dim(self, params: Any, obs_shape: tuple[int, ...]) -> int:
        """Embedding dimension d for per-state observations of shape ``obs_shape``."""
        spec = jax.ShapeDtypeStruct((1, *obs_shape), jnp.float32)
        actions = None
        if self.label == "demo":
            mean, _ = jax.eval_shape(
                lambda p, o: jax.vmap(self.head, in_axes=(None, 0))(
                    self.head_params(p), self.features(p, o)
                ),
                params,
                spec,
            )
            actions = jax.ShapeDtypeStruct(mean.shape, jnp.float32)
        key = jax.random.key(0) if self.label == "sampled" else None
        out = jax.eval_shape(self._embed, params, spec, actions, key, 0)
        return int(out.shape[1])

    def write(
        self,
        params: Any,
        obs: Any,
        out: np.ndarray,
        *,
        actions: Any = None,
        key: jax.Array | None = None,
        row_offset: int = 0,
    ) -> np.ndarray:
        """Embed ``obs`` chunk by chunk straight into ``out`` (see :func:`write_embeddings`).

        Returns
        -------
        numpy.ndarray
            ``out``.
        """
        return write_embeddings(
            self._jitted,
            params,
            obs,
            out,
            actions=actions,
            key=key,
            row_offset=row_offset,
            chunk_rows=self.chunk_rows,
        )


def _pad_rows(x: Any, rows: int) -> Any:
    """Pad a chunk to ``rows`` rows with zeros (numpy stays on the host: no eager device ops)."""
    missing = rows - x.shape[0]
    if missing == 0:
        return x
    if isinstance(x, np.ndarray):
        return np.concatenate([x, np.zeros((missing, *x.shape[1:]), x.dtype)], axis=0)
    return jnp.concatenate([x, jnp.zeros((missing, *x.shape[1:]), x.dtype)], axis=0)


def write_embeddings(
    fn: Callable[..., jax.Array],
    params: Any,
    obs: Any,
    out: np.ndarray,
    *,
    actions: Any = None,
    key: jax.Array | None = None,
    row_offset: int = 0,
    chunk_rows: int = 4096,
) -> np.ndarray:
    """Compute embeddings in fixed-size chunks and copy each into its rows of ``out``.

    Each chunk is dispatched to the device before the previous one is transferred back, so
    device compute and the device-to-host copy overlap (JAX dispatches asynchronously). A chunk
    crosses to the host once (``np.asarray``) and is copied once into ``out`` (``np.copyto``,
    converting to ``out``'s dtype); the host never holds a second copy of the whole batch.

    Parameters
    ----------
    fn : callable
        ``fn(params, obs_chunk, actions_chunk, key, row_offset) -> f32[chunk, d]`` (the jitted
        function of an :class:`Embedder`).
    params : pytree
        Policy parameters, passed through.
    obs : array_like, shape (n, ...)
        All observations: numpy (sliced and padded on the host, then one transfer per chunk;
        the cheapest when the batch size varies) or JAX (sliced on the device).
    out : numpy.ndarray, shape (n, d)
        Destination, e.g. a writable view of a shared-memory loan (``req.targets``,
        ``req.candidates[i:j]``); rows must be contiguous per row.
    actions : array_like, shape (n, A), optional
        Demonstrated actions, chunked alongside ``obs``.
    key : jax.Array, optional
        PRNG key, passed through.
    row_offset : int, optional
        Global index of ``obs[0]``.
    chunk_rows : int, optional
        Rows per chunk; the last chunk is padded to this size (one compile).

    Returns
    -------
    numpy.ndarray
        ``out``.

    Raises
    ------
    ValueError
        If ``out`` does not have ``len(obs)`` rows or is read-only.
    """
    n = int(obs.shape[0])
    if out.ndim != 2 or out.shape[0] != n:
        raise ValueError(f"out must have shape ({n}, d) for {n} observations; got {out.shape}")
    if not out.flags.writeable:
        raise ValueError("out is read-only (a released loan?); pass a writable array or view")
    if n == 0:
        return out
    size = int(chunk_rows)
    pending: tuple[int, int, jax.Array] | None = None
    for start in range(0, n, size):
        stop = min(start + size, n)
        obs_c = _pad_rows(obs[start:stop], size)
        act_c = None if actions is None else _pad_rows(actions[start:stop], size)
        result = fn(params, obs_c, act_c, key, jnp.int32(row_offset + start))
        if pending is not None:
            _copy_chunk(out, *pending)
        pending = (start, stop, result)
    assert pending is not None
    _copy_chunk(out, *pending)
    return out


def _copy_chunk(out: np.ndarray, start: int, stop: int, result: jax.Array) -> None:
    host = np.asarray(result)
    if host.shape[1] != out.shape[1]:
        raise ValueError(f"out has {out.shape[1]} columns but the embedding has {host.shape[1]}")
    np.copyto(out[start:stop], host[: stop - start], casting="same_kind")
