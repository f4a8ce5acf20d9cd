"""The README's LeRobot example end to end: a trained ACT's embeddings ranked by the real selector.

``python -m amf_selector.examples.lerobot_act`` trains a small ``ACTPolicy`` on unequal
demonstrations of a reaching task family, embeds targets / candidates / demonstrations with
``ACTEmbedder`` straight into a loan of the real selector over shared memory, and prints the
ranking. Here: the command runs and prints its picks; its loaned request answers like the same
arrays sent by copy and like the independent float64 numpy reference; and the tasks never
demonstrated are ranked first and a most demonstrated one last (seeds 0-4 all do; the order
in between depends on which goals neighbour which).
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import SCORE_RTOL, well_separated
from reference import reference_rank

from amf_selector.examples.lerobot_act import build_problem, main, rank_next_tasks
from amf_selector.lerobot import ACTEmbedder

DEMOS = [8, 8, 4, 2, 0, 0]


@pytest.fixture(scope="module")
def problem():
    return build_problem(DEMOS, train_steps=150, seed=0)


def test_the_command_runs_against_the_selector(selector, capsys):
    assert main(["--instance", selector, "--train-steps", "10", "--demos", "3", "0", "1"]) == 0
    printed = capsys.readouterr().out
    assert "ACT trained 10 steps on 80 demo frames" in printed
    assert "demonstrate next: tasks [" in printed


def test_the_selector_ranks_the_undemonstrated_tasks_first(client, problem):
    ranking = rank_next_tasks(client, problem, batch_size=2)

    targets, demos = ACTEmbedder(problem.policy), ACTEmbedder(problem.policy, label="demo")
    arrays = {
        "targets": targets(problem.targets).numpy(),
        "candidates": targets(problem.candidates).numpy(),
        "conditioning": demos(problem.demos).numpy(),
        "target_tasks": problem.target_tasks,
        "candidate_block": problem.candidate_block,
        "block_task": problem.block_task,
    }
    copied = client.rank(**arrays, batch_size=2, n_tasks=len(DEMOS))
    ref = reference_rank(**arrays, batch_size=2, n_tasks=len(DEMOS))
    # Scores task by task (the order of near-tied tasks may differ by rounding).
    for got in (ranking, copied):
        by_task = dict(zip(got.tasks.tolist(), got.scores.tolist(), strict=True))
        ref_by_task = dict(zip(ref.tasks.tolist(), ref.scores.tolist(), strict=True))
        assert by_task.keys() == ref_by_task.keys()
        for task, score in ref_by_task.items():
            assert by_task[task] == pytest.approx(score, rel=SCORE_RTOL, abs=1e-9)
    if well_separated(ref, "amf"):
        assert ranking.picks.tolist() == ref.picks
    np.testing.assert_allclose(ranking.scores, copied.scores, rtol=1e-6)

    never = {c for c, k in enumerate(DEMOS) if k == 0}
    most = {c for c, k in enumerate(DEMOS) if k == max(DEMOS)}
    order = ranking.tasks.tolist()
    assert set(order[: len(never)]) == never, f"ranking {order}, never demonstrated {never}"
    assert order[-1] in most, f"ranking {order}: last should be one of {most}"
    assert set(ranking.picks.tolist()) <= never
