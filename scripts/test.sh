#!/usr/bin/env bash
# The whole test suite, as CI runs it: set-up, Rust lints, Rust unit and multi-process tests,
# pytest (which includes the ruff lint and format checks of all Python code) in .venv and, for the
# PyTorch producer, in .venv-torch, the API docs, the wheel's smoke test in a fresh virtual
# environment, and a bounded fuzz run.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh

echo "==> cargo fmt --check"
cargo fmt --all -- --check
echo "==> cargo clippy -D warnings"
cargo clippy --release --workspace --all-targets --quiet -- -D warnings

echo "==> cargo test (release)"
# libnvrtc from .venv (python/requirements-dev.txt), as an absolute path (cargo runs each test in
# its package directory): the GPU kernels' compile test needs it; no GPU
# is needed or used here (the GPU tests are scripts/gpu_test.sh, on a machine with one).
nvrtc_lib=$(find "$PWD/.venv" -type f -name 'libnvrtc.so.*' -printf '%h\n' 2>/dev/null | head -n 1)
export LD_LIBRARY_PATH="${nvrtc_lib:+$nvrtc_lib:}${LD_LIBRARY_PATH:-}"
cargo test --release --workspace
echo "==> pytest"
AMF_SELECTOR_BIN="$PWD/target/release/amf-selector" .venv/bin/python -m pytest tests/python -q
if [ -x .venv-torch/bin/python ]; then
  echo "==> pytest tests/torch (.venv-torch: torch, LeRobot, Metaworld)"
  AMF_SELECTOR_BIN="$PWD/target/release/amf-selector" .venv-torch/bin/python -m pytest tests/torch -q
else
  echo "==> skipping tests/torch: no .venv-torch (scripts/setup.sh makes it with Python >= 3.12)"
fi
# The API documentation builds without warnings (rustdoc, pdoc), and the wheel works on its own:
# built from this clone, installed into a fresh virtual environment, served and ranked from there.
bash scripts/docs.sh
bash scripts/wheel_smoke.sh
# A bounded fuzz run of the wire decoders (zero crashes to pass); ~7 min from a clean clone, most
# of it building cargo-fuzz and the instrumented targets. AMF_FUZZ_SECONDS=0 skips it.
if [[ "${AMF_FUZZ_SECONDS:-20}" != 0 ]]; then
  echo "==> fuzz (${AMF_FUZZ_SECONDS:-20} s per target)"
  bash scripts/fuzz.sh "${AMF_FUZZ_SECONDS:-20}"
fi
