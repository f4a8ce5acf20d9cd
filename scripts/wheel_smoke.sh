#!/usr/bin/env bash
# The wheel as a user gets it: build it from this checkout, install it into a fresh virtual
# environment with nothing else, and from there serve, rank one request and stop
# (tests/python/wheel_smoke.py). Run by scripts/test.sh after scripts/setup.sh, whose release
# build the wheel reuses (cargo's target/ of the workspace: only the binary is relinked, if that).
set -euo pipefail
cd "$(dirname "$0")/.."

out=target/wheels
rm -rf "$out"
mkdir -p "$out"
echo "==> building the wheel: pip wheel ./python"
started=$(date +%s)
CARGO_TARGET_DIR="$PWD/target" .venv/bin/python -m pip wheel --quiet --disable-pip-version-check \
  --no-deps --wheel-dir "$out" ./python
wheel=$(realpath "$out"/amf_selector-*.whl)
echo "    $wheel ($(du -h "$wheel" | cut -f1), $(( $(date +%s) - started )) s)"

scratch=$(mktemp -d "${TMPDIR:-/tmp}/amf-wheel-smoke.XXXXXX")
trap 'rm -rf "$scratch"' EXIT
base_python=$(.venv/bin/python -c 'import sys; print(sys._base_executable)')
echo "==> installing it into a fresh virtual environment ($("$base_python" --version))"
"$base_python" -m venv "$scratch/venv"
"$scratch/venv/bin/python" -m pip install --quiet --disable-pip-version-check "$wheel"
cp tests/python/wheel_smoke.py "$scratch/"
# Outside the checkout, no override, nothing of the new environment on PATH.
(cd "$scratch" && env -u AMF_SELECTOR_BIN -u PYTHONPATH PATH=/usr/bin:/bin \
  "$scratch/venv/bin/python" wheel_smoke.py "$wheel")
