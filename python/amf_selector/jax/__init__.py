"""JAX helpers of amf-selector: last-layer embeddings of JAX policies, and a JAX MLP policy.

Requires ``pip install -r python/requirements-jax.txt`` (jax, and flax for flax models).

:class:`Embedder` turns a policy ``obs -> features -> head`` into per-state AMF-NN embeddings
(the loss gradient w.r.t. the last layer with an ``expected``, ``sampled`` or ``demo`` label, the
last-layer features, or the output gradient), jitted once and written chunk by chunk into a
numpy array or a shared-memory view loaned by :meth:`amf_selector.Client.loan`. See
``python/amf_selector/jax/README.md`` for plain pytrees, flax linen and flax nnx models.

:mod:`amf_selector.jax.policy` has the MLP Gaussian policy, behavioural cloning and the
adaptive prior used by the MJX demo (:mod:`amf_selector.demo.mjx`).
"""

from .embeddings import (
    EMBEDDINGS,
    LABELS,
    Embedder,
    closed_form_embeddings,
    dense_gaussian_head,
    embedding_dim,
    gaussian_nll,
    init_dense_gaussian_head,
    output_gradient_embeddings,
    vmap_grad_embeddings,
    write_embeddings,
)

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
