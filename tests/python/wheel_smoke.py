"""Smoke test of an installed wheel, as ``scripts/wheel_smoke.sh`` runs it.

It runs in a fresh virtual environment that holds the wheel and its dependencies only, from a
folder outside the checkout, without ``AMF_SELECTOR_BIN`` and with nothing of the environment
on ``PATH``: :func:`amf_selector.selector_process` must find the binary the wheel installed,
serve, rank one request and stop, and every version must agree. Not collected by pytest (it
needs that environment); usage: ``python wheel_smoke.py WHEEL``.
"""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
from pathlib import Path

import numpy as np

import amf_selector


def check_installation(wheel: Path) -> Path:
    """Check where the package and the binary come from and that the versions agree."""
    prefix = Path(sys.prefix).resolve()
    package = Path(amf_selector.__file__).resolve()
    assert prefix in package.parents, f"amf_selector imported from {package}, not from {prefix}"
    binary = amf_selector.default_selector_binary().resolve()
    assert prefix in binary.parents, f"the selector binary {binary} is not the wheel's"
    version = importlib.metadata.version("amf-selector")
    assert amf_selector.__version__ == version, (amf_selector.__version__, version)
    assert wheel.name.startswith(f"amf_selector-{version}-"), (wheel.name, version)
    shown = subprocess.run(
        [str(binary), "--version"], capture_output=True, text=True, check=True, timeout=30
    ).stdout.strip()
    expected = f"amf-selector {version} (wire protocol {amf_selector.PROTOCOL_VERSION})"
    assert shown == expected, (shown, expected)
    return binary


def rank_one_request() -> amf_selector.Ranking:
    """Serve, rank a request whose answer is known, stop.

    Task 0's block repeats four target rows; task 1's block is tiny and nearly orthogonal to
    every target, so observing it teaches almost nothing: ``amf`` must rank task 0 first and
    pick it.
    """
    rng = np.random.default_rng(7)
    dim = 16
    targets = rng.normal(size=(64, dim)).astype(np.float32)
    candidates = np.concatenate([targets[:4], 1e-3 * rng.normal(size=(4, dim))])
    with amf_selector.selector_process() as instance, amf_selector.Client(instance) as client:
        ranking = client.rank(
            targets=targets,
            candidates=candidates.astype(np.float32),
            candidate_block=np.repeat(np.arange(2, dtype=np.uint32), 4),
            block_task=np.arange(2, dtype=np.uint32),
            objective="amf",
            batch_size=1,
        )
    assert list(ranking.tasks) == [0, 1], ranking.summary()
    assert list(ranking.picks) == [0], ranking.summary()
    assert ranking.scores[0] > 100 * ranking.scores[1] > 0, ranking.summary()
    return ranking


def main(argv: list[str]) -> int:
    """Run the checks; the exit status says whether they passed."""
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    binary = check_installation(Path(argv[1]))
    ranking = rank_one_request()
    tasks = [int(t) for t in ranking.tasks]
    print(f"wheel smoke test passed: {binary} served, ranked tasks {tasks}, stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
