"""LeRobot's ACT and Diffusion Policy in the Metaworld fine-tuning loop (``--policy act``, ...).

:class:`LeRobotLoopPolicy` is the :class:`~amf_selector.demo.metaworld_policy.LoopPolicy` of
LeRobot 0.6.1's real ``ACTPolicy`` and ``DiffusionPolicy``, built offline with random weights
(:mod:`amf_selector.lerobot.build`: no pre-trained backbone, nothing downloaded) in a small
configuration (:data:`ACT_SHORT`, :data:`DIFFUSION_SHORT`) that trains on 2 CPU cores in
seconds.

**Frames.** A policy sees LeRobot frames, as a ``LeRobotDataset`` yields them
(:func:`episode_frames`): ``observation.state`` is Metaworld's state, and the one-hot task code
is ``observation.environment_state`` (both policies need an image or an environment state
besides the robot state, and LeRobot leaves an ``ENV`` feature unnormalised, so the code of a
task never seen in pre-training stays a 1); no images. ``action`` is the chunk the config's
``action_delta_indices`` name (ACT: the next ``chunk_size`` actions; Diffusion: ``horizon``
actions from ``n_obs_steps - 1`` steps back), with the observation steps its
``observation_delta_indices`` name, indices past an episode's ends clamped and flagged in
``action_is_pad``, as LeRobot's datasets do. Frames go through the policy's own pre-processor
(``make_pre_post_processors``) with statistics of the pre-training frames (:func:`frame_stats`).

**Training.** Pre-training is behavioural cloning with the policy's own loss
(``policy.forward``): ACT's masked L1 (with ``use_vae=False``: the scripted experts are
deterministic, so the VAE's latent has nothing to encode, and without it the training loss is
exactly the L1 whose Laplace likelihood the embeddings and the importance weights use; the KL
term and its weight drop out) and Diffusion's denoising loss. Each round fine-tunes on the
fine-tuning demonstrations.

**The adaptive prior** ``pi = alpha(c) pi_theta + (1 - alpha(c)) pi_0`` follows
``python/amf_selector/lerobot/README.md``:

* ACT: both components are Laplace distributions of one scale ``b`` (the maximum-likelihood
  scale of ``pi_0`` on held-out demonstrations, :func:`amf_selector.lerobot.laplace_scale`)
  around the fine-tuned and the pre-trained chunks; fine-tuning maximises the mixture's
  log-likelihood of the demonstrated chunks with alpha learned
  (:meth:`amf_selector.torch.AdaptivePrior.mix` and ``posterior_loss``), and an episode acts
  with the component of the larger weight (``pi_theta`` once alpha(c) > 1/2).
* Diffusion: the mixture is one in sampling and its likelihood is only a bound, so alpha(c) is
  not learned but fixed by the task's fine-tuning demonstrations ``n_c``:
  ``alpha(c) = 1 - (1 - alpha0) / (1 + n_c)`` (alpha0 for a task never demonstrated, so it acts
  with ``pi_0``; past 1/2 from its first demonstration on); ``pi_theta`` is fine-tuned with the
  denoising loss alone.

``amf-noprior`` pins alpha at 1 (``pi_theta`` alone) for both.

**Pool requests.** Embeddings by :class:`amf_selector.lerobot.ACTEmbedder` (the ``--label``,
``expected`` by default) and :class:`amf_selector.lerobot.DiffusionEmbedder` (the denoising
loss's gradient at each state's own chunk of the trajectory's actions, ``K = 8`` stratified
timesteps), every ``state_stride``-th state paired with every task (the same draws for every
task). Importance weights: for ACT, the trajectory log-likelihoods
(:func:`amf_selector.lerobot.episode_log_likelihoods`) of the mixture of the components'
per-frame Laplace log-likelihoods of the action taken (``log_prob(steps=1)``). Diffusion Policy
has no tractable likelihood and the lerobot README's two choices are its ELBO, tempered, or no
importance weights; the demo leaves them out (``traj_loglik`` all zero: every trajectory
re-paired with a task weighs the same), because the ELBO of a policy pre-trained on some tasks
is not informative on the others: measured on this short configuration after pre-training on
reach, trajectory ELBOs differ between tasks by hundreds to thousands of nats, with push's own
demonstrations scored higher under reach's task code than under push's, so at the request's
temperature (0.02) every task's weights fall on one trajectory (an effective sample size of
1.0-1.3).

**Rollouts.** An episode acts with one component (the one of the larger weight; for the pool's
sampled episodes drawn with probability alpha(c)) through LeRobot's ``select_action`` and its
queues, on a per-episode copy reset at the start (episodes of several tasks step side by side
in a worker). ACT executes each predicted chunk's ``n_action_steps`` actions (no temporal
ensembling); a sampled ACT episode adds Laplace noise of scale ``b`` to each action, the
distribution its importance weights assume. Diffusion samples with DDIM (deterministic given
its initial noise) from noise drawn from the episode's seed, so every episode is a function of
its seed.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from ..lerobot import (
    ACTEmbedder,
    DiffusionEmbedder,
    build,
    episode_log_likelihoods,
    laplace_scale,
)
from ..torch import L1, AdaptivePrior
from .metaworld_env import ACTION_DIM, EnvConfig, Episode, StepFn
from .metaworld_policy import fit, mixture_alpha, start_mixture

if TYPE_CHECKING:
    from .metaworld import LoopConfig

__all__ = [
    "ACT_SHORT",
    "DIFFUSION_SHORT",
    "LeRobotActor",
    "LeRobotLoopPolicy",
    "Pretrained",
    "Tuned",
    "episode_frames",
    "frame_stats",
]

STATE, ENV_STATE, ACTION, IS_PAD, TASK = (
    "observation.state",
    "observation.environment_state",
    "action",
    "action_is_pad",
    "task_index",
)

#: ACT's short configuration: a chunk of 8 executed whole, one encoder and one decoder layer of
#: width 64, no VAE (the module docstring says why).
ACT_SHORT: dict[str, Any] = {
    "chunk_size": 8,
    "n_action_steps": 8,
    "dim_model": 64,
    "n_heads": 4,
    "dim_feedforward": 128,
    "n_encoder_layers": 1,
    "n_decoder_layers": 1,
    "use_vae": False,
}
#: Diffusion Policy's short configuration: 2 observation steps, a 16-step chunk of which 8 are
#: executed, a two-level U-Net (32, 64), 100 training timesteps and 10 DDIM steps to act.
DIFFUSION_SHORT: dict[str, Any] = {
    "n_obs_steps": 2,
    "horizon": 16,
    "n_action_steps": 8,
    "down_dims": (32, 64),
    "diffusion_step_embed_dim": 32,
    "kernel_size": 3,
    "noise_scheduler_type": "DDIM",
    "num_train_timesteps": 100,
    "num_inference_steps": 10,
}
#: Stratified timesteps per row of a Diffusion embedding (DiffusionEmbedder's default).
DIFFUSION_TIMESTEPS_PER_ROW = 8
#: Floor of a state coordinate's spread in the normalisation statistics (as the MLP's): a
#: coordinate that barely moves in the pre-training frames is not blown up on other tasks.
MIN_SPREAD = 0.05


# ----------------------------------------------------------------------------------------------
# Frames


def episode_frames(
    episodes: Sequence[Episode],
    config: Any,
    n_tasks: int,
    *,
    stride: int = 1,
    task: int | None = None,
) -> dict[str, torch.Tensor]:
    """LeRobot frames of every ``stride``-th step of ``episodes`` (raw: before the pre-processor).

    Parameters
    ----------
    episodes : sequence of Episode
        Trajectories (states and actions).
    config : ACTConfig or DiffusionConfig
        Its ``observation_delta_indices`` (``None``: one observation per frame) and
        ``action_delta_indices`` give each frame's observation steps and action chunk.
    n_tasks : int
        Length of the one-hot task code.
    stride : int, optional
        Frames at steps ``0, stride, 2 stride, ...`` of each episode.
    task : int, optional
        Pair every frame with this task (default: each episode's own).

    Returns
    -------
    dict of str to torch.Tensor
        ``observation.state`` (n, [n_obs,] S), ``observation.environment_state`` (n, [n_obs,]
        T), ``action`` (n, chunk, A), ``action_is_pad`` (n, chunk) and ``task_index`` (n,).
    """
    obs_delta = config.observation_delta_indices
    act_delta = np.asarray(config.action_delta_indices)
    codes = np.eye(n_tasks, dtype=np.float32)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (STATE, ENV_STATE, ACTION, IS_PAD, TASK)}
    for e in episodes:
        last = e.length - 1
        steps = np.arange(0, e.length, stride)
        if obs_delta is None:
            states = e.states[steps]
        else:
            states = e.states[np.clip(steps[:, None] + np.asarray(obs_delta), 0, last)]
        wanted = steps[:, None] + act_delta
        c = e.task if task is None else task
        parts[STATE].append(states)
        parts[ENV_STATE].append(np.broadcast_to(codes[c], (*states.shape[:-1], n_tasks)))
        parts[ACTION].append(e.actions[np.clip(wanted, 0, last)])
        parts[IS_PAD].append((wanted < 0) | (wanted > last))
        parts[TASK].append(np.full(steps.shape[0], c, np.int64))
    return {k: torch.from_numpy(np.ascontiguousarray(np.concatenate(v))) for k, v in parts.items()}


def frame_stats(frames: dict[str, torch.Tensor]) -> dict[str, dict[str, torch.Tensor]]:
    """Normalisation statistics of pre-training frames, as a ``LeRobotDataset``'s ``meta.stats``.

    Mean, std, min and max of ``observation.state`` and ``action`` over every frame (and
    observation step). Each state coordinate's std is floored at :data:`MIN_SPREAD` and its
    min-max range widened to at least twice that around its centre: LeRobot divides by these
    (Diffusion's MIN_MAX), and a coordinate that is constant in the pre-training tasks (an
    object that never moves) would otherwise blow up on the others. The action's min and max
    are Metaworld's action box ``[-1, 1]``, not the data's.
    """
    state = frames[STATE].reshape(-1, frames[STATE].shape[-1]).double()
    centre = (state.amax(0) + state.amin(0)) / 2
    half = torch.clamp((state.amax(0) - state.amin(0)) / 2, min=MIN_SPREAD)
    action = frames[ACTION].reshape(-1, frames[ACTION].shape[-1]).double()
    stats = {
        STATE: {
            "mean": state.mean(0),
            "std": torch.clamp(state.std(0, correction=0), min=MIN_SPREAD),
            "min": centre - half,
            "max": centre + half,
        },
        ACTION: {
            "mean": action.mean(0),
            "std": torch.clamp(action.std(0, correction=0), min=MIN_SPREAD),
            "min": torch.full((action.shape[1],), -1.0, dtype=torch.float64),
            "max": torch.full((action.shape[1],), 1.0, dtype=torch.float64),
        },
    }
    return {k: {s: v.float() for s, v in d.items()} for k, d in stats.items()}


# ----------------------------------------------------------------------------------------------
# What the loop passes around


@dataclass
class Pretrained:
    """The frozen ``pi_0`` and what goes with it.

    Attributes
    ----------
    policy : ACTPolicy or DiffusionPolicy
        ``pi_0``, in eval mode.
    preprocessor, postprocessor : lerobot.processor.DataProcessorPipeline
        The policy's own pipelines (normalisation with :func:`frame_stats` of the pre-training
        frames).
    scale : float or None
        ACT's Laplace scale ``b`` (normalised action units), ``None`` for Diffusion.
    """

    policy: nn.Module
    preprocessor: Any
    postprocessor: Any
    scale: float | None

    def normalise(self, frames: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Run frames through the pre-processor; keep the frames' own keys."""
        out = self.preprocessor(dict(frames))
        return {key: out[key] for key in frames}


@dataclass
class Tuned:
    """The policy being fine-tuned: ``pi_theta`` mixed with the frozen ``pi_0``.

    Attributes
    ----------
    mixture : AdaptivePrior
        ``mixture.policy`` is ``pi_theta``, ``mixture.prior`` ``pi_0``; its ``alpha_logit`` are
        the task weights (learned for ACT, set from counts for Diffusion, pinned at 1 without
        the prior).
    pretrained : Pretrained
        Pre-processor, post-processor and scale.
    adaptive : bool
        Whether the adaptive prior is on.
    """

    mixture: AdaptivePrior
    pretrained: Pretrained
    adaptive: bool


# ----------------------------------------------------------------------------------------------
# The loop's policy


class LeRobotLoopPolicy:
    """ACT or Diffusion Policy as the fine-tuning loop uses it (module docstring).

    Parameters
    ----------
    name : {"act", "diffusion"}
        Which policy.
    env : EnvConfig
        The environment (state size, tasks).
    config : LoopConfig
        The loop: steps, minibatch, learning rates, alpha0, the prior's strength, label.

    Raises
    ------
    ValueError
        For an unknown name, or ``label="sampled"`` with Diffusion (its embedding has no label).
    """

    def __init__(self, name: str, env: EnvConfig, config: LoopConfig) -> None:
        if name not in ("act", "diffusion"):
            raise ValueError(f"policy: unknown LeRobot policy {name!r}; known are act, diffusion")
        if name == "diffusion" and config.label != "expected":
            raise ValueError(
                f"label: {config.label!r} does not apply to --policy diffusion: its embedding is "
                "the gradient of the denoising loss at the trajectory's own actions, with no "
                "expected/sampled choice (leave --label at expected)"
            )
        self.name, self.env, self.config = name, env, config
        self.n_tasks = env.n_tasks
        self.options = dict(ACT_SHORT if name == "act" else DIFFUSION_SHORT)

    def describe(self) -> dict[str, Any]:
        """Return the LeRobot config fields set here and how the prior and embeddings work."""
        from lerobot import __version__ as lerobot_version

        out: dict[str, Any] = {
            "lerobot": lerobot_version,
            "class": "ACTPolicy" if self.name == "act" else "DiffusionPolicy",
            "config": {k: list(v) if isinstance(v, tuple) else v for k, v in self.options.items()},
            "inputs": f"{STATE} (Metaworld state), {ENV_STATE} (one-hot task)",
        }
        if self.name == "act":
            out["prior"] = "Laplace mixture of pi_theta and pi_0 chunks, scale b, alpha learned"
            out["embedding"] = f"ACTEmbedder, label {self.config.label}"
            out["log_likelihood"] = "Laplace, scale b, action at its own state (steps=1)"
        else:
            out["prior"] = "mixture in sampling, alpha(c) = 1 - (1 - alpha0) / (1 + n_c)"
            out["embedding"] = (
                f"DiffusionEmbedder, {DIFFUSION_TIMESTEPS_PER_ROW} stratified timesteps per row"
            )
            out["log_likelihood"] = "none: importance weights left out (traj_loglik = 0)"
        return out

    # ------------------------------------------------------------------------------------------
    # Building and training

    def _build(self, seed: int) -> nn.Module:
        inputs, outputs = build.state_features(self.env.state_dim, self.n_tasks, ACTION_DIM)
        make = build.act_policy if self.name == "act" else build.diffusion_policy
        return make(inputs, outputs, seed=seed, **self.options)

    def _frames(self, episodes: Sequence[Episode], config: Any, **kw: Any) -> dict:
        return episode_frames(episodes, config, self.n_tasks, **kw)

    def pretrain(
        self, demos: Sequence[Episode], held_out: Sequence[Episode], seed: int
    ) -> Pretrained:
        """Behavioural cloning of a fresh policy with its own loss on ``demos``.

        ``held_out`` (demonstrations of the pre-training tasks it is not trained on) fit ACT's
        Laplace scale ``b``.
        """
        from lerobot.policies.factory import make_pre_post_processors

        policy = self._build(seed)
        frames = self._frames(demos, policy.config)
        pre, post = make_pre_post_processors(policy.config, dataset_stats=frame_stats(frames))
        pretrained = Pretrained(policy, pre, post, None)
        batch = pretrained.normalise(frames)
        self._fit(policy, lambda rows: policy.forward(_take(batch, rows))[0], batch, seed, "pre")
        if self.name == "act":
            held = pretrained.normalise(self._frames(held_out, policy.config))
            pretrained.scale = laplace_scale(policy, held)
        return pretrained

    def _fit(
        self,
        module: nn.Module,
        loss: Any,
        batch: dict[str, torch.Tensor],
        seed: int,
        stage: str,
        alpha: nn.Parameter | None = None,
    ) -> None:
        """Minibatch Adam on ``loss(rows)``, the module in training mode, seeded by ``seed``.

        ``module`` is the policy, or the mixture (whose ``policy`` is trained: ``pi_0`` stays
        in eval mode); ``alpha``, when given, is trained too at the alpha learning rate.
        """
        cfg = self.config
        policy = module.policy if isinstance(module, AdaptivePrior) else module
        params: dict[str, Any] = {"theta": list(policy.parameters())}
        lr = {"theta": cfg.pretrain_lr if stage == "pre" else cfg.finetune_lr}
        if alpha is not None:
            params["alpha"], lr["alpha"] = [alpha], cfg.alpha_lr
        # ACT's dropout and Diffusion's noise and timesteps draw from torch's global generator:
        # seeded here, every run of this (seed, round) trains the same way.
        torch.manual_seed(int(seed))
        module.train()
        fit(
            params,
            loss,
            int(batch[ACTION].shape[0]),
            steps=cfg.pretrain_steps if stage == "pre" else cfg.finetune_steps,
            batch_size=cfg.minibatch,
            lr=lr,
            seed=seed,
        )
        module.eval()

    def start(self, prior: Pretrained, adaptive: bool) -> Tuned:
        """Return ``pi_theta`` (a copy of ``pi_0``) mixed with a frozen copy of ``pi_0``."""
        # Diffusion's alpha is set from counts, not learned.
        mixture = start_mixture(
            prior.policy, self.n_tasks, self.config, adaptive, learn_alpha=self.name == "act"
        )
        return Tuned(mixture, prior, adaptive)

    def finetune(self, tuned: Tuned, demos: Sequence[Episode], adaptive: bool, seed: int) -> None:
        """Fine-tune ``pi_theta`` on the fine-tuning demonstrations (and set or learn alpha)."""
        mixture, theta = tuned.mixture, tuned.mixture.policy
        batch = tuned.pretrained.normalise(self._frames(demos, theta.config))
        if self.name == "act" and adaptive:
            laplace = L1(scale=float(tuned.pretrained.scale or 1.0))
            valid = ~batch[IS_PAD]
            with torch.no_grad():  # pi_0's chunks do not change: once, not per step
                chunk_0 = mixture.prior.predict_action_chunk(batch)
            logp_0 = laplace.log_prob(chunk_0, batch[ACTION], valid)

            def loss(rows: torch.Tensor) -> torch.Tensor:
                rows_batch = _take(batch, rows)
                chunk = theta.model(rows_batch)[0]  # ACTPolicy.forward's prediction, with grad
                logp = laplace.log_prob(chunk, rows_batch[ACTION], valid[rows])
                return mixture.posterior_loss(mixture.mix(rows_batch[TASK], logp, logp_0[rows]))

            self._fit(mixture, loss, batch, seed, "fine", alpha=mixture.alpha_logit)
            return
        self._fit(mixture, lambda rows: theta.forward(_take(batch, rows))[0], batch, seed, "fine")
        if self.name == "diffusion" and adaptive:
            counts = np.bincount([e.task for e in demos], minlength=self.n_tasks)
            alpha = 1.0 - (1.0 - self.config.alpha0) / (1.0 + counts)
            with torch.no_grad():
                mixture.alpha_logit.copy_(torch.from_numpy(np.log(alpha / (1.0 - alpha))))

    # ------------------------------------------------------------------------------------------
    # The pool request

    def _embedder(self, policy: nn.Module) -> ACTEmbedder | DiffusionEmbedder:
        if self.name == "act":
            return ACTEmbedder(policy, label=self.config.label)
        return DiffusionEmbedder(policy, timesteps_per_row=DIFFUSION_TIMESTEPS_PER_ROW)

    def embeddings(
        self, tuned: Tuned, trajectories: Sequence[Episode], stride: int, seed: int
    ) -> np.ndarray:
        """Embed every ``stride``-th frame with every task by the adapter of ``pi_theta``."""
        theta = tuned.mixture.policy
        embedder = self._embedder(theta)
        out: np.ndarray | None = None
        for c in range(self.n_tasks):
            frames = self._frames(trajectories, theta.config, stride=stride, task=c)
            batch = tuned.pretrained.normalise(frames)
            if out is None:
                out = np.empty((self.n_tasks, batch[ACTION].shape[0], embedder.dim()), np.float32)
            # row_offset 0 for every task: a state gets the same draws paired with any task.
            if isinstance(embedder, DiffusionEmbedder):
                embedder.write(batch, out=out[c], seed=seed)
            else:
                sampled = self.config.label == "sampled"
                embedder.write(batch, out=out[c], seed=seed if sampled else None)
        assert out is not None
        return out

    def log_likelihoods(
        self, tuned: Tuned, trajectories: Sequence[Episode], seed: int
    ) -> np.ndarray:
        """Return the mixture's per-frame log-likelihoods summed per trajectory, every task.

        ACT only; Diffusion's are all zero (no importance weights: module docstring).
        """
        if self.name == "diffusion":
            return np.zeros((len(trajectories), self.n_tasks), np.float32)
        mixture, pretrained = tuned.mixture, tuned.pretrained
        config = mixture.policy.config
        components = [mixture.policy, mixture.prior] if tuned.adaptive else [mixture.policy]
        embedders = [ACTEmbedder(p) for p in components]
        scale = float(pretrained.scale or 1.0)

        def log_prob(batch: dict[str, torch.Tensor]) -> torch.Tensor:
            logp = [e.log_prob(batch, scale=scale, steps=1) for e in embedders]
            if len(logp) == 1:  # alpha pinned at 1: pi_theta's own
                return logp[0]
            return mixture.mix(batch[TASK], logp[0], logp[1])

        lengths = [e.length for e in trajectories]
        episode = torch.from_numpy(np.repeat(np.arange(len(trajectories)), lengths))
        with torch.no_grad():
            out = episode_log_likelihoods(
                log_prob,
                lambda c: pretrained.normalise(self._frames(trajectories, config, task=c)),
                episode,
                n_episodes=len(trajectories),
                n_tasks=self.n_tasks,
            )
        return out.numpy()

    # ------------------------------------------------------------------------------------------
    # Acting

    def actor(self, tuned: Tuned) -> LeRobotActor:
        """Return the rollout actor of ``tuned``."""
        prior = tuned.mixture.prior
        return LeRobotActor(
            tuned.mixture.policy,
            prior,
            # The frozen pi_0 under both names: pickled once to the workers, not twice.
            replace(tuned.pretrained, policy=prior),
            self.alpha(tuned),
            self.n_tasks,
        )

    def alpha(self, tuned: Tuned) -> np.ndarray:
        """Return alpha(c) per task."""
        return mixture_alpha(tuned.mixture)


def _take(batch: dict[str, torch.Tensor], rows: torch.Tensor) -> dict[str, torch.Tensor]:
    return {key: value[rows] for key, value in batch.items()}


class LeRobotActor:
    """Acts with ``pi_theta`` or ``pi_0`` through LeRobot's ``select_action``, in rollout workers.

    Parameters
    ----------
    theta, prior : ACTPolicy or DiffusionPolicy
        The two components, in eval mode (pickled to the workers once per rollout).
    pretrained : Pretrained
        Pre- and post-processor, and ACT's Laplace scale (the noise of sampled episodes).
    alpha : numpy.ndarray, shape (T,)
        Weight of ``theta`` per task.
    n_tasks : int
        Number of tasks T (the one-hot code).
    """

    def __init__(
        self,
        theta: nn.Module,
        prior: nn.Module,
        pretrained: Pretrained,
        alpha: np.ndarray,
        n_tasks: int,
    ) -> None:
        self.theta, self.prior, self.pretrained = theta.eval(), prior.eval(), pretrained
        self.alpha = np.asarray(alpha, np.float64)
        self.n_tasks = int(n_tasks)

    def episode(self, task: int, seed: int, stochastic: bool) -> StepFn:
        """Return the step function of one episode of ``task`` (module docstring)."""
        generator = torch.Generator().manual_seed(int(seed))
        weight = float(self.alpha[task])
        if stochastic:
            use_theta = float(torch.rand((), generator=generator)) < weight
        else:
            use_theta = weight > 0.5
        # A shallow copy shares the weights but has its own queues, which reset() empties: the
        # episodes of a wave step side by side, each with its own observation and action queue.
        policy = copy.copy(self.theta if use_theta else self.prior)
        policy.reset()
        code = torch.zeros(self.n_tasks)
        code[task] = 1.0
        config = policy.config
        diffusion = hasattr(config, "horizon")
        scale = self.pretrained.scale if stochastic and not diffusion else None
        pretrained = self.pretrained

        def step(raw_obs: np.ndarray, state: np.ndarray) -> np.ndarray:
            obs = {STATE: torch.from_numpy(state), ENV_STATE: code}
            batch = pretrained.normalise(obs)
            with torch.no_grad():
                if diffusion:
                    noise = torch.randn((1, config.horizon, ACTION_DIM), generator=generator)
                    action = policy.select_action(batch, noise=noise)
                else:
                    action = policy.select_action(batch)
                if scale is not None:
                    action = action + _laplace(action.shape, scale, generator)
            return pretrained.postprocessor(action)[0].numpy()

        return step


def _laplace(shape: tuple[int, ...], scale: float, generator: torch.Generator) -> torch.Tensor:
    """Laplace(0, scale) noise by the inverse CDF of uniforms from ``generator``."""
    u = torch.rand(shape, generator=generator) - 0.5
    return -scale * torch.sign(u) * torch.log1p(-2.0 * u.abs().clamp(max=0.5 - 1e-7))
