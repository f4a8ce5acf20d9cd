#!/usr/bin/env bash
# One-time (idempotent) set-up of a fresh clone: release build of the selector, a Python virtual
# environment in .venv with the pinned test tools and the amf_selector package (editable).
set -euo pipefail
cd "$(dirname "$0")/.."

pick_python() {
  # Python >= 3.11 is required; 3.12 is preferred (the JAX/LeRobot producers need it).
  for candidate in "${PYTHON:-}" python3.12 "$HOME/.pyenv/versions/3.12.1/bin/python" python3.13 python3.11 python3; do
    [ -n "$candidate" ] || continue
    if command -v "$candidate" >/dev/null 2>&1 &&
       "$candidate" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
      echo "$candidate"; return 0
    fi
  done
  echo "error: no Python >= 3.11 found; set PYTHON=/path/to/python3.12" >&2
  return 1
}

echo "==> building amf-selector (release)"
cargo build --release --workspace --quiet

if [ ! -x .venv/bin/python ]; then
  py=$(pick_python)
  echo "==> creating .venv with $py ($("$py" --version))"
  "$py" -m venv .venv
fi
echo "==> installing Python packages into .venv"
.venv/bin/python -m pip install --quiet --disable-pip-version-check -r python/requirements-dev.txt
.venv/bin/python -m pip install --quiet --disable-pip-version-check --no-deps -e ./python
if .venv/bin/python -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)'; then
  echo "==> installing the JAX/MJX producer's packages (python/requirements-jax.txt)"
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -r python/requirements-jax.txt
else
  echo "==> Python < 3.12: skipping JAX/MJX (jax 0.12 needs 3.12); its tests will be skipped"
fi
echo "==> set-up done: target/release/amf-selector, .venv"
