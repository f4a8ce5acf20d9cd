#!/usr/bin/env bash
# One-time (idempotent) set-up of a fresh clone: release build of the selector, a Python virtual
# environment in .venv with the pinned test tools, the amf_selector package (editable, with the
# binary beside python, as the wheel installs it) and the JAX/MJX producer, and a second one in
# .venv-torch for the PyTorch/LeRobot/Metaworld producer (their pins conflict with JAX/MJX's:
# mujoco 3.3.0 vs 3.17, numpy < 2.3). Each step prints how long it took.
set -euo pipefail
cd "$(dirname "$0")/.."

pick_python() {
  # The first Python >= 3.$1 found; 3.12 is preferred (the JAX/LeRobot producers need it).
  local minor=$1
  for candidate in "${PYTHON:-}" python3.12 "$HOME/.pyenv/versions/3.12.1/bin/python" python3.13 python3.11 python3; do
    [ -n "$candidate" ] || continue
    if command -v "$candidate" >/dev/null 2>&1 &&
       "$candidate" -c "import sys; sys.exit(0 if sys.version_info >= (3, $minor) else 1)" 2>/dev/null; then
      echo "$candidate"; return 0
    fi
  done
  echo "error: no Python >= 3.$minor found; set PYTHON=/path/to/python3.12" >&2
  return 1
}

step_started=0
step() {  # step "what": print it and start its clock; the next step (or `done_step`) prints the time
  done_step
  echo "==> $*"
  step_started=$(date +%s)
}
done_step() {
  if [ "$step_started" != 0 ]; then
    echo "    ($(( $(date +%s) - step_started )) s)"
    step_started=0
  fi
}

step "building amf-selector (release)"
cargo build --release --workspace --quiet

if [ ! -x .venv/bin/python ]; then
  py=$(pick_python 11)
  step "creating .venv with $py ($("$py" --version))"
  "$py" -m venv .venv
fi
step "installing Python packages into .venv"
.venv/bin/python -m pip install --quiet --disable-pip-version-check -r python/requirements-dev.txt
# The package, editable (Python changes need no reinstall) and built by maturin as the wheel is,
# which also puts the binary beside python (.venv/bin/amf-selector); maturin is the one pinned in
# .venv (no isolated build environment to make; its build hook runs `maturin` from PATH). pip
# runs again only when python/pyproject.toml changes; after a cargo build, that binary is
# refreshed by a copy.
stamp=.venv/.amf-selector-pyproject.sha256
want=$(sha256sum python/pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ] || ! .venv/bin/python -c 'import amf_selector' 2>/dev/null; then
  PATH="$PWD/.venv/bin:$PATH" .venv/bin/python -m pip install --quiet --disable-pip-version-check \
    --no-deps --no-build-isolation -e ./python
  echo "$want" > "$stamp"
fi
cmp -s target/release/amf-selector .venv/bin/amf-selector ||
  install -m 755 target/release/amf-selector .venv/bin/amf-selector
if .venv/bin/python -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)'; then
  step "installing the JAX/MJX producer's packages (python/requirements-jax.txt)"
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -r python/requirements-jax.txt
else
  echo "==> Python < 3.12: skipping JAX/MJX (jax 0.12 needs 3.12); its tests will be skipped"
fi

# The torch environment: ~5 GB and ~5 min from the network the first time (torch with its CUDA
# wheels: PyPI has no CPU-only torch), seconds afterwards: pip runs again only when the pins or
# the package metadata change (a stamp of their hash in .venv-torch). AMF_SETUP_TORCH=0 skips it.
if [ "${AMF_SETUP_TORCH:-1}" = 0 ]; then
  echo "==> AMF_SETUP_TORCH=0: skipping .venv-torch"
elif torch_py=$(pick_python 12 2>/dev/null); then
  if [ ! -x .venv-torch/bin/python ]; then
    step "creating .venv-torch with $torch_py ($("$torch_py" --version))"
    "$torch_py" -m venv .venv-torch
  fi
  stamp=.venv-torch/.amf-requirements.sha256
  want=$(cat python/requirements-torch.txt python/pyproject.toml | sha256sum | cut -d' ' -f1)
  if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    step "installing the PyTorch/LeRobot producer's packages into .venv-torch (python/requirements-torch.txt)"
    .venv-torch/bin/python -m pip install --quiet --disable-pip-version-check -r python/requirements-torch.txt
    .venv-torch/bin/python -m pip install --quiet --disable-pip-version-check --no-deps -e ./python
    echo "$want" > "$stamp"
  else
    echo "==> .venv-torch is up to date with python/requirements-torch.txt"
  fi
else
  echo "==> no Python >= 3.12: skipping .venv-torch (torch/LeRobot need 3.12); tests/torch will not run"
fi
done_step
echo "==> set-up done: target/release/amf-selector, .venv, .venv-torch"
