#!/usr/bin/env bash
# The wheel as a user gets it: build it from this checkout, install it into a fresh virtual
# environment with nothing else, and from there serve, rank one request and stop
# (tests/python/wheel_smoke.py). Run by scripts/test.sh after scripts/setup.sh, whose release
# build the wheel reuses (cargo's target/ of the workspace: only the binary is relinked, if that)
# and whose .venv holds the pinned maturin. Each step prints how long it took.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD

out=target/wheels
rm -rf "$out"
mkdir -p "$out"
# maturin itself, as a wheel to publish is built (`pip wheel ./python` runs the same backend, but
# first builds an isolated environment for it: ~30 s more of CI time, nothing more tested).
echo "==> building the wheel: maturin build --release (python/pyproject.toml)"
started=$(date +%s)
(cd python && CARGO_TARGET_DIR="$root/target" "$root/.venv/bin/maturin" build --release --quiet \
  --out "$root/$out")
wheel=$(realpath "$out"/amf_selector-*.whl)
echo "    $wheel ($(du -h "$wheel" | cut -f1), $(( $(date +%s) - started )) s)"

scratch=$(mktemp -d "${TMPDIR:-/tmp}/amf-wheel-smoke.XXXXXX")
trap 'rm -rf "$scratch"' EXIT
base_python=$(.venv/bin/python -c 'import sys; print(sys._base_executable)')
echo "==> installing it into a fresh virtual environment ($("$base_python" --version))"
started=$(date +%s)
# Not even pip in it: .venv's pip installs into it (--python). The wheel and its own dependencies
# only; the constraints file installs nothing, it holds them to the versions CI tests (and pip's
# cache already has). No byte-compiling: that is the first import's job, and half the time here.
"$base_python" -m venv --without-pip "$scratch/venv"
.venv/bin/python -m pip --python "$scratch/venv/bin/python" install --quiet --no-compile \
  --disable-pip-version-check --constraint python/requirements-dev.txt "$wheel"
echo "    ($(( $(date +%s) - started )) s)"
cp tests/python/wheel_smoke.py "$scratch/"
# Outside the checkout, no override, nothing of the new environment on PATH.
echo "==> smoke test from that environment: serve, rank one request, stop"
started=$(date +%s)
(cd "$scratch" && env -u AMF_SELECTOR_BIN -u PYTHONPATH PATH=/usr/bin:/bin \
  "$scratch/venv/bin/python" wheel_smoke.py "$wheel")
echo "    ($(( $(date +%s) - started )) s)"
