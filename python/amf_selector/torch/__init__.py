"""PyTorch helpers of amf-selector: last-layer embeddings of any torch policy.

Requires torch (``python/requirements-torch.txt``, installed into ``.venv-torch`` by
``scripts/setup.sh``). The client core never imports this package.

:class:`Embedder` turns a policy ``model`` and its last layer ``head`` into per-state AMF-NN
embeddings: the gradient of the behavioural-cloning loss (:class:`GaussianNLL`, :class:`MSE`,
:class:`L1` or a per-sample callable) w.r.t. the head's parameters at an ``expected``,
``sampled`` or ``demo`` label, the head's input features, or the output gradient; returned as a
tensor or written chunk by chunk into a numpy array or a shared-memory view loaned by
:meth:`amf_selector.Client.loan`. :func:`trajectory_log_likelihoods` gives the ``traj_loglik``
of a pool request, and :class:`AdaptivePrior` the per-task mixture with the frozen pre-trained
policy that holds off forgetting. See ``python/amf_selector/torch/README.md``.
"""

from .batch import count_rows, slice_rows
from .chunks import ChunkCopy, HostCopy, TensorCopy, check_out, write_chunks
from .embedder import EMBEDDINGS, METHODS, Embedder, NonFiniteEmbeddingError
from .loglik import trajectory_log_likelihoods
from .losses import L1, LABELS, LOSSES, MSE, CallableLoss, GaussianNLL, element_weights
from .noise import NOISE_KINDS, row_noise
from .prior import AdaptivePrior

__all__ = [
    "EMBEDDINGS",
    "L1",
    "LABELS",
    "LOSSES",
    "METHODS",
    "MSE",
    "NOISE_KINDS",
    "AdaptivePrior",
    "CallableLoss",
    "ChunkCopy",
    "Embedder",
    "GaussianNLL",
    "HostCopy",
    "NonFiniteEmbeddingError",
    "TensorCopy",
    "check_out",
    "count_rows",
    "element_weights",
    "row_noise",
    "slice_rows",
    "trajectory_log_likelihoods",
    "write_chunks",
]
