#!/usr/bin/env bash
# API documentation: rustdoc of the amf-bridge and amf-selector crates (every public item
# documented: missing_docs is denied in both; every rustdoc warning is an error here) and the
# Python API reference of amf_selector, generated from its numpy-style docstrings by pdoc.
# Output: target/doc/amf_bridge/index.html, target/doc/amf_selector/index.html,
# target/python-doc/index.html. Needs scripts/setup.sh first (.venv holds pdoc).
set -euo pipefail
cd "$(dirname "$0")/.."

echo "==> rustdoc: cargo doc --no-deps (both crates)"
RUSTDOCFLAGS="${RUSTDOCFLAGS:-} -D warnings" cargo doc --release --no-deps --workspace --quiet

echo "==> Python API reference: pdoc"
# The package and each of its public modules and subpackages (pdoc descends into those itself;
# the package's __all__ would hide them). A subpackage whose framework is not installed in .venv
# (e.g. torch) is left out with a note; any other import error fails the build. One process
# finds and documents them, so jax and mujoco are imported once.
rm -rf target/python-doc
# PDOC_ALLOW_EXEC: mujoco's glfw probe runs a subprocess at import, which pdoc blocks otherwise.
PDOC_ALLOW_EXEC=1 .venv/bin/python - <<'PY'
import importlib
import pkgutil
import sys
from pathlib import Path

import pdoc
import pdoc.render

import amf_selector

names = ["amf_selector"]
# A package that fails to import is excluded below when it is met; walk_packages then cannot
# descend into it, which is what onerror=... silences. "!name" is pdoc's exclusion pattern: it
# descends into everything else itself.
for info in pkgutil.walk_packages(amf_selector.__path__, "amf_selector.", onerror=lambda _: None):
    if any(part.startswith("_") for part in info.name.split(".")):
        continue
    try:
        importlib.import_module(info.name)
    except ModuleNotFoundError as err:
        if (err.name or "").split(".")[0] == "amf_selector":
            raise
        print(f"    {info.name}: left out ({err.name} is not installed here)", file=sys.stderr)
        names.append(f"!{info.name}")
pdoc.render.configure(docformat="numpy")
pdoc.pdoc(*names, output_directory=Path("target/python-doc"))
PY
echo "    target/doc/amf_selector/index.html, target/python-doc/index.html"
