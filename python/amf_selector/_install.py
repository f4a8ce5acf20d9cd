"""Where this package runs from: an installed wheel, or a checkout of the repository.

Two answers depend on it: which ``amf-selector`` binary a script should start, and the
package's version. The wheel carries the binary (maturin's binary bindings put it in the
environment's scripts directory, beside ``python``) and takes its version from the Rust
workspace's ``Cargo.toml``, the one place the version is written; a checkout has that
``Cargo.toml`` and its own ``cargo build --release`` output.
"""

from __future__ import annotations

import importlib.metadata
import os
import sys
import sysconfig
import tomllib
from pathlib import Path

__all__ = ["BINARY_NAME", "checkout_root", "installed_binary", "package_version"]

#: The distribution's name on PyPI and in ``pip install``.
DISTRIBUTION = "amf-selector"
#: The selector executable's file name.
BINARY_NAME = "amf-selector"


def checkout_root() -> Path | None:
    """Return the repository root when the package is imported from a checkout, else ``None``.

    A checkout is recognised by the Rust workspace around the ``python/`` folder (an editable
    install, or ``PYTHONPATH=python``); an installed wheel has none.
    """
    root = Path(__file__).resolve().parents[2]
    if (root / "Cargo.toml").is_file() and (root / "selector" / "Cargo.toml").is_file():
        return root
    return None


def _is_executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def installed_binary() -> Path | None:
    """Return the ``amf-selector`` binary installed with this package, if there is one.

    The wheel's own file list (``RECORD``) says where pip put it, whatever the installation
    scheme (virtual environment, ``--user``, ``--prefix``); without it, the scripts directories
    of this interpreter are searched.
    """
    try:
        files = importlib.metadata.distribution(DISTRIBUTION).files or []
    except importlib.metadata.PackageNotFoundError:
        files = []
    for file in files:
        if file.name == BINARY_NAME:
            path = Path(str(file.locate())).resolve()
            if _is_executable(path):
                return path
    schemes = [sysconfig.get_path("scripts"), sysconfig.get_path("scripts", f"{os.name}_user")]
    for folder in [*schemes, str(Path(sys.executable).parent)]:
        path = Path(folder) / BINARY_NAME
        if _is_executable(path):
            return path
    return None


def package_version() -> str:
    """Return the version: the workspace's ``Cargo.toml`` in a checkout, else the wheel's.

    Both are the same number in an installed wheel (maturin writes the crate's version into its
    metadata); reading the checkout's file keeps a stale editable install from reporting an
    old one.
    """
    root = checkout_root()
    if root is not None:
        manifest = tomllib.loads((root / "Cargo.toml").read_text(encoding="utf-8"))
        return str(manifest["workspace"]["package"]["version"])
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"
