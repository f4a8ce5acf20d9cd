"""The package and the suite are ruff-clean (lint and format), as CI checks."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PATHS = ["python", "tests/python", "tests/torch", "benches"]


@pytest.mark.parametrize("command", [["check"], ["format", "--check"]], ids=" ".join)
def test_ruff(command):
    proc = subprocess.run(
        [sys.executable, "-m", "ruff", *command, *PATHS],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if "No module named ruff" in proc.stderr:
        pytest.fail("ruff is not installed: pip install -r python/requirements-dev.txt")
    assert proc.returncode == 0, proc.stdout + proc.stderr
