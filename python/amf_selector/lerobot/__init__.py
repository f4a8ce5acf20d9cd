"""LeRobot adapters of amf-selector: AMF-NN embeddings of ACT and Diffusion Policy.

Built on :mod:`amf_selector.torch` (requires ``.venv-torch``: torch, lerobot 0.6.1 and
diffusers, installed by ``scripts/setup.sh``). The client core never imports this package.

* :class:`ACTEmbedder`: gradients of ACT's masked L1 over its action chunk w.r.t.
  ``model.action_head`` (``expected``, ``sampled`` or ``demo`` label), and a Laplace
  log-likelihood of its actions (:meth:`ACTEmbedder.log_prob`, scale :func:`laplace_scale`).
* :class:`DiffusionEmbedder`: gradients of Diffusion Policy's denoising loss w.r.t. the U-Net's
  final 1x1 convolution at noises and stratified timesteps drawn per row, and the DDPM evidence
  lower bound (:meth:`DiffusionEmbedder.elbo`).
* :func:`episode_log_likelihoods`: a pool request's ``traj_loglik`` from per-frame
  log-likelihoods.
* :mod:`amf_selector.lerobot.build` (imported on its own: it imports LeRobot): small ACT and
  Diffusion policies built offline from a config, random weights, no pre-trained backbone.

Both take LeRobot batches after the policy's own pre-processor
(``make_pre_post_processors(cfg, dataset_stats=...)``). See
``python/amf_selector/lerobot/README.md``.
"""

from .act import ACTEmbedder, laplace_scale
from .batch import BatchSpec, policy_batch
from .diffusion import DiffusionEmbedder
from .loglik import episode_log_likelihoods

__all__ = [
    "ACTEmbedder",
    "BatchSpec",
    "DiffusionEmbedder",
    "episode_log_likelihoods",
    "laplace_scale",
    "policy_batch",
]
