#!/usr/bin/env bash
# The whole test suite, as CI runs it: set-up, Rust lints, Rust unit and multi-process tests, and
# pytest (which includes the ruff lint and format checks of all Python code).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh

echo "==> cargo fmt --check"
cargo fmt --all -- --check
echo "==> cargo clippy -D warnings"
cargo clippy --release --workspace --all-targets --quiet -- -D warnings

echo "==> cargo test (release)"
cargo test --release --workspace
echo "==> pytest"
AMF_SELECTOR_BIN="$PWD/target/release/amf-selector" .venv/bin/python -m pytest tests/python -q
# The bounded fuzz run (scripts/fuzz.sh) is not part of CI yet: it has not been verified from a
# clean clone within CI's time budget. Run it by hand: bash scripts/fuzz.sh 60
