"""End to end: the Metaworld fine-tuning loop against the real selector process (the CLI)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from amf_selector.demo import metaworld as demo  # noqa: E402
from amf_selector.process import default_selector_binary  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
ROUNDS = 2
# Two tasks, pre-trained on reach only; tiny budgets: this checks the loop, not the science.
SHORT = [
    "--tasks", "reach,push", "--seeds", "1", "--rounds", str(ROUNDS), "--eval-episodes", "1",
    "--pretrain-demos", "2", "--pretrain-steps", "100", "--finetune-steps", "20",
    "--horizon", "60", "--hidden", "32,32", "--quiet",
]  # fmt: skip


def _run(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    binary = default_selector_binary()
    if not binary.is_file():
        pytest.fail(f"selector binary {binary} is missing: run `cargo build --release`")
    env = {**os.environ, "AMF_SELECTOR_BIN": str(binary)}
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "amf_selector.demo.metaworld",
            "--out",
            str(out),
            *SHORT,
            *extra,
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


def test_cli_runs_every_strategy_against_the_selector_and_resumes(tmp_path):
    out = tmp_path / "out"
    start = time.monotonic()
    proc = _run(out)
    elapsed = time.monotonic() - start
    assert proc.returncode == 0, proc.stdout + proc.stderr
    record = json.loads((out / "results.json").read_text())
    runs = record["runs"]
    assert [r["strategy"] for r in runs] == list(demo.STRATEGIES)
    for run in runs:
        assert run["setting"] == "2 tasks/mismatch" and run["seeds"] == 1
        assert len(run["curve"]) == ROUNDS and all(0.0 <= v <= 1.0 for v in run["curve"])
        assert run["auc"] == pytest.approx(sum(run["curve"]) / ROUNDS, abs=1e-6)
        assert sum(run["demos_per_task"]) == ROUNDS
        (seed,) = run["per_seed"]
        assert len(seed["picks"]) == ROUNDS and len(seed["success_per_task"][-1]) == 2
        alpha = seed["alpha_final"]
        assert all(0.0 < a < 1.0 for a in alpha) == run["adaptive_prior"]
    by_name = {r["strategy"]: r for r in runs}
    # rebalance sees the privileged counts (reach pre-trained twice): it asks for push.
    assert by_name["rebalance"]["demos_per_task"] == [0, ROUNDS]
    # Every strategy of a seed starts from the same pre-trained policy and evaluation episodes.
    assert len({r["initial_success"] for r in runs}) == 1
    (setting,) = record["settings"]
    assert setting["pretrain_tasks"] == ["reach-v3"]
    assert all(0.0 <= s <= 1.0 for s in setting["expert_success"])
    assert 0.0 <= setting["first_state_classifier"]["accuracy"] <= 1.0
    assert record["machine"]["cores"] >= 1
    assert (out / "success.png").stat().st_size > 1000
    assert "amf-uniform [90% CI]" in proc.stdout and "demonstrations per task" in proc.stdout
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert len(lines) == len(demo.STRATEGIES)

    # Interrupted after one run: the next invocation keeps it and runs the rest.
    (out / "runs.jsonl").write_text(lines[0] + "\n" + lines[1][:40])  # a torn second line
    # The partial output of an interrupted run: what finished, summarized without a selector.
    partial = _run(out, "--summarize")
    assert partial.returncode == 0, partial.stdout + partial.stderr
    assert "summarizing: 1 of 5 runs" in partial.stdout
    (only,) = json.loads((out / "results.json").read_text())["runs"]
    assert only["strategy"] == runs[0]["strategy"] and only["curve"] == runs[0]["curve"]
    again = _run(out)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "resuming: 1 of 5 runs" in again.stdout
    kept = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()[2:]]
    assert [k["strategy"] for k in kept] == list(demo.STRATEGIES)[1:]
    rerun = json.loads((out / "results.json").read_text())["runs"]
    for a, b in zip(runs, rerun, strict=True):
        assert a["curve"] == b["curve"] and a["demos_per_task"] == b["demos_per_task"]
    print(f"short loop: {elapsed:.0f} s")


def test_bad_arguments_are_refused_with_the_option_named(tmp_path, capsys):
    cases = [
        (["--strategies", "amf,oracle"], "--strategies: unknown ['oracle']"),
        (["--tasks", "reach,dor-open"], "tasks: unknown Metaworld task 'dor-open'"),
        (["--pretrain-tasks", "window-open"], "pretrain-tasks: window-open-v3 not among"),
        (["--rounds", "0"], "rounds must be >= 1"),
        (["--summarize", "--fresh"], "--summarize reads DIR/runs.jsonl"),
    ]
    for extra, message in cases:
        with pytest.raises(SystemExit) as exit_:
            demo.main(["--out", str(tmp_path), "--tasks", "reach,push", *extra])
        assert exit_.value.code == 2 and message in capsys.readouterr().err, extra


def test_settings_and_config_are_checked():
    setting = demo.make_setting("shared-scene", None, 100, None)
    assert setting.env.goal == "fixed" and setting.pretrain == (0,) and setting.mismatch
    assert demo.make_setting("mt10", "all", 100, None).name == "mt10/no mismatch"
    assert demo.make_setting("mt10", "push,door-open", 100, None).pretrain == (1, 3)
    with pytest.raises(ValueError, match="state-stride"):
        demo.LoopConfig(state_stride=0)
    with pytest.raises(ValueError, match="temperature"):
        demo.LoopConfig(temperature=0.0)
    full = demo.settings_from_args(demo._parser().parse_args(["--out", "x", "--full"]))
    assert [s.name for s in full] == [
        "mt10/mismatch",
        "mt10/no mismatch",
        "shared-scene/mismatch",
        "shared-scene/no mismatch",
    ]
