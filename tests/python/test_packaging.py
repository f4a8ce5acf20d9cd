"""One version and one set of pins: the wheel, the crates, the binary and the requirements files.

The wheel itself (built from a clean clone, installed into a fresh virtual environment, smoke
tested there) is checked by ``scripts/wheel_smoke.sh``, which CI runs.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import amf_selector
from amf_selector import PROTOCOL_VERSION

REPO = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((REPO / "python" / "pyproject.toml").read_text(encoding="utf-8"))
EXTRAS: dict[str, list[str]] = PYPROJECT["project"]["optional-dependencies"]
_PIN = re.compile(r"^([A-Za-z0-9_.\[\]-]+?)(?:\[[^\]]*\])?==([^\s;#]+)")

#: Which extras mirror which requirements file (the environment the file builds).
MIRRORS = {
    "requirements-dev.txt": ["dev", "demo"],
    "requirements-jax.txt": ["jax"],
    "requirements-torch.txt": ["torch", "lerobot", "metaworld"],
}
#: Files that pin a whole environment (a pip freeze): every pin of the extras must be one of
#: theirs, but they pin far more than the extras ask for.
FROZEN = {"requirements-torch.txt"}


def pins(lines: list[str]) -> dict[str, str]:
    """``name -> version`` of every ``name==version`` line (names normalised as pip does)."""
    out = {}
    for line in lines:
        match = _PIN.match(line.strip())
        if match:
            out[re.sub(r"[-_.]+", "-", match.group(1)).lower()] = match.group(2)
    return out


def workspace_version() -> str:
    manifest = tomllib.loads((REPO / "Cargo.toml").read_text(encoding="utf-8"))
    return manifest["workspace"]["package"]["version"]


def test_every_dependency_is_pinned():
    requirements = [*PYPROJECT["project"]["dependencies"], *sum(EXTRAS.values(), [])]
    loose = [r for r in requirements if "==" not in r and not r.startswith("numpy>=")]
    assert not loose, f"unpinned dependencies in python/pyproject.toml: {loose}"
    assert PYPROJECT["build-system"]["requires"] == ["maturin==1.16.0"]
    # .venv's maturin (editable install, scripts/wheel_smoke.sh) is the build backend's.
    dev = (REPO / "python" / "requirements-dev.txt").read_text(encoding="utf-8").splitlines()
    assert pins(dev)["maturin"] == "1.16.0"


@pytest.mark.parametrize("name", sorted(MIRRORS))
def test_extras_mirror_the_requirements_files(name: str):
    path = REPO / "python" / name
    if not path.is_file():
        pytest.skip(f"python/{name} does not exist (yet)")
    wanted = pins(path.read_text(encoding="utf-8").splitlines())
    extras = {}
    for extra in MIRRORS[name]:
        extras.update(pins(EXTRAS[extra]))
    if name == "requirements-dev.txt":
        extras.update(pins(PYPROJECT["project"]["dependencies"]))
        wanted.pop("numpy", None)  # the package needs numpy >= 1.26; CI pins one version
    different = {k: (v, wanted.get(k)) for k, v in extras.items() if wanted.get(k) != v}
    missing = [] if name in FROZEN else sorted(set(wanted) - set(extras))
    assert not different, f"extras {MIRRORS[name]} disagree with python/{name}: {different}"
    assert not missing, f"python/{name} pins {missing}, which no extra {MIRRORS[name]} has"


def test_the_crates_inherit_the_workspace_version():
    for crate in ("bridge", "selector"):
        manifest = tomllib.loads((REPO / crate / "Cargo.toml").read_text(encoding="utf-8"))
        assert manifest["package"]["version"] == {"workspace": True}, crate
    assert "version" in PYPROJECT["project"]["dynamic"]
    assert "version" not in PYPROJECT["project"]


def test_python_and_binary_report_the_same_versions(selector_bin: Path):
    assert amf_selector.__version__ == workspace_version()
    shown = subprocess.run(
        [str(selector_bin), "--version"], capture_output=True, text=True, check=True, timeout=30
    ).stdout.strip()
    assert shown == f"amf-selector {workspace_version()} (wire protocol {PROTOCOL_VERSION})"
    proc = subprocess.run(
        [sys.executable, "-m", "amf_selector", "--version"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
        env={"AMF_SELECTOR_BIN": str(selector_bin), "PATH": ""},
    )
    client, binary = proc.stdout.strip().splitlines()
    assert client == (
        f"amf-selector {amf_selector.__version__} (Python client, wire protocol {PROTOCOL_VERSION})"
    )
    assert binary == f"{shown}: {selector_bin}"


def test_the_binary_is_found_without_configuration(monkeypatch, tmp_path: Path):
    from amf_selector import _install, process

    monkeypatch.delenv("AMF_SELECTOR_BIN", raising=False)
    root = _install.checkout_root()
    assert root == REPO  # the suite runs from a checkout
    built = REPO / "target" / "release" / "amf-selector"
    if built.is_file():
        assert process.default_selector_binary() == built
    # As an installed wheel sees it: no checkout; the binary beside the interpreter wins over PATH.
    fake = tmp_path / "amf-selector"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    monkeypatch.setattr(process, "checkout_root", lambda: None)
    monkeypatch.setattr(process, "installed_binary", lambda: fake)
    assert process.default_selector_binary() == fake
    monkeypatch.setattr(process, "installed_binary", lambda: None)
    monkeypatch.setenv("PATH", str(tmp_path))
    assert process.default_selector_binary() == fake
    monkeypatch.setenv("PATH", "")
    assert process.default_selector_binary() == Path("amf-selector")
    monkeypatch.setenv("AMF_SELECTOR_BIN", "/explicit/override")
    assert process.default_selector_binary() == Path("/explicit/override")
