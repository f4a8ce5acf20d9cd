"""Rank tasks for a LeRobot ACT policy: its embeddings, over shared memory, by the real selector.

A multi-task reaching problem in LeRobot's data layout: a point must reach one of ``T`` goals on
the unit circle; each frame holds ``observation.state`` (the position),
``observation.environment_state`` (a one-hot of the task: how this ACT policy is told its
task), the next ``chunk_size`` expert actions ``action`` and ``action_is_pad``. The tasks were
demonstrated unequally (``--demos``, default ``8 8 4 2 0 0``). An ``ACTPolicy`` (small config,
built offline, random initial weights) is trained for 150 steps on those
demonstrations through LeRobot's own pre-processor and ``policy.forward`` loss, and then:

* target rows: frames of expert episodes of every task (the states that matter), embedded
  with ``label="expected"`` (deterministic, no actions needed);
* candidate blocks: two fresh expert episodes per task (proxies of its next demonstration);
* conditioning rows: the demonstrations so far, embedded at their actions (``label="demo"``,
  the exact gradient of ACT's own L1 loss);

all written straight into a shared-memory loan of the running selector, which answers with
the ranking and a batch of tasks to demonstrate next. The tasks never demonstrated come first.

Start a selector first::

    amf-selector serve --instance demo
    python -m amf_selector.examples.lerobot_act --instance demo

Needs ``.venv-torch`` (torch, lerobot 0.6.1; ``scripts/setup.sh`` makes it). Nothing is
downloaded (``HF_HUB_OFFLINE=1``, no pre-trained backbone).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing may be downloaded

import torch  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.act.configuration_act import ACTConfig  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402

import amf_selector  # noqa: E402
from amf_selector.lerobot import ACTEmbedder  # noqa: E402

EPISODE_STEPS = 20
CHUNK = 10


@dataclass
class Problem:
    """The example's policy, pre-processor and (pre-processed) frames."""

    policy: ACTPolicy
    n_tasks: int
    demos: dict[str, Any]  # conditioning frames, with actions
    targets: dict[str, Any]  # target frames
    target_tasks: np.ndarray  # u32[N]
    candidates: dict[str, Any]  # candidate frames, block after block
    candidate_block: np.ndarray  # u32[R]
    block_task: np.ndarray  # u32[K]
    train_seconds: float
    final_loss: float


def reach_episodes(task: int, n_tasks: int, episodes: int, rng: np.random.Generator) -> dict:
    """Expert episodes of one task as LeRobot frames (raw, before the pre-processor).

    The expert moves 20% of the way to the goal each step, plus a little noise; each frame's
    ``action`` is the chunk of the next ``CHUNK`` expert actions, padded (``action_is_pad``)
    past the episode's end.
    """
    goal = np.array(
        [math.cos(2 * math.pi * task / n_tasks), math.sin(2 * math.pi * task / n_tasks)]
    )
    states, chunks, pads = [], [], []
    for _ in range(episodes):
        x = rng.uniform(-0.3, 0.3, size=2)
        path, actions = [], []
        for _ in range(EPISODE_STEPS):
            a = 0.2 * (goal - x) + rng.normal(scale=0.01, size=2)
            path.append(x)
            actions.append(a)
            x = x + a
        actions_arr = np.asarray(actions)
        for t in range(EPISODE_STEPS):
            chunk = np.zeros((CHUNK, 2))
            steps = min(CHUNK, EPISODE_STEPS - t)
            chunk[:steps] = actions_arr[t : t + steps]
            chunk[steps:] = actions_arr[-1]  # LeRobot repeats the last frame as padding
            states.append(path[t])
            chunks.append(chunk)
            pads.append(np.arange(CHUNK) >= steps)
    n = len(states)
    one_hot = np.zeros((n, n_tasks))
    one_hot[:, task] = 1.0
    return {
        "observation.state": torch.tensor(np.asarray(states), dtype=torch.float32),
        "observation.environment_state": torch.tensor(one_hot, dtype=torch.float32),
        "action": torch.tensor(np.asarray(chunks), dtype=torch.float32),
        "action_is_pad": torch.tensor(np.asarray(pads)),
        "task_index": torch.full((n,), task, dtype=torch.int64),
    }


def _concat(parts: list[dict]) -> dict:
    return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}


def _stats(frames: dict) -> dict[str, dict[str, torch.Tensor]]:
    """Per-feature mean/std/min/max over the frames, as a LeRobotDataset's ``meta.stats``."""
    out = {}
    for key in ("observation.state", "observation.environment_state", "action"):
        x = frames[key].reshape(-1, frames[key].shape[-1])
        out[key] = {"mean": x.mean(0), "std": x.std(0), "min": x.min(0)[0], "max": x.max(0)[0]}
    return out


def build_problem(demos_per_task: list[int], *, train_steps: int = 150, seed: int = 0) -> Problem:
    """Make the frames, train a small ACT on the demonstrations, return everything pre-processed.

    Parameters
    ----------
    demos_per_task : list of int
        Demonstrated episodes of each task so far (T = its length).
    train_steps : int, optional
        Adam steps of ACT's own ``policy.forward`` loss on the demonstrations.
    seed : int, optional
        Seed of the data and the weights.
    """
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    n_tasks = len(demos_per_task)
    demos = _concat([reach_episodes(c, n_tasks, k, rng) for c, k in enumerate(demos_per_task) if k])
    targets = _concat([reach_episodes(c, n_tasks, 2, rng) for c in range(n_tasks)])
    blocks = [reach_episodes(c, n_tasks, 1, rng) for c in range(n_tasks) for _ in range(2)]

    cfg = ACTConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(n_tasks,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        dim_model=64,
        n_heads=4,
        dim_feedforward=128,
        n_encoder_layers=2,
        n_decoder_layers=1,
        use_vae=False,  # ACT's L1 alone: with the VAE off the latent is always zero
        pretrained_backbone_weights=None,
        device="cpu",
    )
    policy = ACTPolicy(cfg)
    preprocess, _ = make_pre_post_processors(cfg, dataset_stats=_stats(demos))
    demos_in = preprocess(demos)

    start = time.perf_counter()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    policy.train()
    frames = {k: v for k, v in demos_in.items() if isinstance(v, torch.Tensor)}
    n_demo = frames["action"].shape[0]
    loss = torch.zeros(())
    for _ in range(train_steps):
        pick = torch.randint(0, n_demo, (32,))
        loss, _ = policy.forward({k: v[pick] for k, v in frames.items()})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()

    block_rows = [b["action"].shape[0] for b in blocks]
    return Problem(
        policy=policy,
        n_tasks=n_tasks,
        demos=demos_in,
        targets=preprocess(targets),
        target_tasks=targets["task_index"].numpy().astype(np.uint32),
        candidates=preprocess(_concat(blocks)),
        candidate_block=np.repeat(np.arange(len(blocks)), block_rows).astype(np.uint32),
        block_task=np.repeat(np.arange(n_tasks), 2).astype(np.uint32),
        train_seconds=time.perf_counter() - start,
        final_loss=float(loss.detach()),
    )


def rank_next_tasks(
    client: amf_selector.Client, problem: Problem, *, objective: str = "amf", batch_size: int = 2
) -> amf_selector.Ranking:
    """Embed the frames straight into a loan and ask the selector (the README's example)."""
    policy = problem.policy
    targets = ACTEmbedder(policy)  # label="expected": deterministic, no actions needed
    demos = ACTEmbedder(policy, label="demo")  # the gradient of ACT's own L1 at the demos
    with client.loan(
        n_targets=len(problem.target_tasks),
        n_candidates=len(problem.candidate_block),
        dim=targets.dim(),
        n_blocks=len(problem.block_task),
        n_tasks=problem.n_tasks,
        n_conditioning=problem.demos["action"].shape[0],
        target_tasks=True,
    ) as req:
        targets.write(problem.targets, out=req.targets)
        targets.write(problem.candidates, out=req.candidates)
        demos.write(problem.demos, out=req.conditioning)
        req.target_tasks[:] = problem.target_tasks
        req.candidate_block[:] = problem.candidate_block
        req.block_task[:] = problem.block_task
        return req.send(objective=objective, batch_size=batch_size)


def main(argv: list[str] | None = None) -> int:
    """Train the small ACT, rank the tasks with the selector, print the table and the picks."""
    parser = argparse.ArgumentParser(
        prog="python -m amf_selector.examples.lerobot_act",
        description="Rank which task to demonstrate next for a LeRobot ACT policy.",
    )
    parser.add_argument("--instance", default="default", help="selector instance name")
    parser.add_argument(
        "--demos",
        type=int,
        nargs="+",
        default=[8, 8, 4, 2, 0, 0],
        help="demonstrated episodes per task so far (one number per task)",
    )
    parser.add_argument("--train-steps", type=int, default=150, help="ACT training steps")
    parser.add_argument("--objective", default="amf", help="amf, vtl, uncertainty, ...")
    parser.add_argument("--batch-size", type=int, default=2, help="number of picks B")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data and weights")
    parser.add_argument("--connect-timeout", type=float, default=5.0, help="seconds")
    args = parser.parse_args(argv)

    problem = build_problem(args.demos, train_steps=args.train_steps, seed=args.seed)
    print(
        f"ACT trained {args.train_steps} steps on {problem.demos['action'].shape[0]} demo frames "
        f"({args.demos} episodes per task) in {problem.train_seconds:.1f} s, final L1 "
        f"{problem.final_loss:.3f}"
    )
    try:
        client = amf_selector.Client(args.instance, connect_timeout=args.connect_timeout)
    except amf_selector.SelectorNotRunning as err:
        print(err, file=sys.stderr)
        return 1
    with client:
        ranking = rank_next_tasks(
            client, problem, objective=args.objective, batch_size=args.batch_size
        )
    print(ranking.summary())
    print(f"demonstrate next: tasks {ranking.picks.tolist()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
