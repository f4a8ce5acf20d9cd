"""Fixtures of the torch suite: the real selector (shared with tests/python) and small policies.

The suite runs in ``.venv-torch`` (``.venv-torch/bin/python -m pytest tests/torch``). The
selector process support and the independent numpy reference live in ``tests/python``; that
directory is put on ``sys.path`` so both suites share one copy of them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

import torch  # noqa: E402  (a missing torch must fail the suite, not skip it)
from selector_support import client, running_selector, selector  # noqa: E402

__all__ = ["client", "running_selector", "selector"]


@pytest.fixture(autouse=True)
def _deterministic_torch() -> None:
    """Seed torch's global generator and use one thread.

    The models are tiny, and on the shared 2-core machine two threads under load were 10x
    slower than one.
    """
    torch.manual_seed(0)
    torch.set_num_threads(1)
