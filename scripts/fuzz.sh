#!/usr/bin/env bash
# Fuzz the wire contract for a bounded time: request validation of every kind, the section-table
# parser and the response decoder (fuzz/fuzz_targets/*). Zero crashes is the pass criterion.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET]      (default 60; AMF_FUZZ_SECONDS also works)
#
# cargo-fuzz drives libFuzzer with nightly-only rustc flags (-Zsanitizer=address, sancov). On the
# stable toolchain pinned here RUSTC_BOOTSTRAP=1 unlocks them; the AddressSanitizer runtime ships
# with stable rustc. cargo-fuzz itself is installed pinned (--locked) when missing.
#
# The committed seeds (fuzz/corpus/TARGET/seed-*) are real encoded requests and answers, written
# by `cargo test --release --test fuzz_corpus` (see tests/rust/fuzz_corpus.rs). New inputs the
# fuzzer finds go to fuzz/target/corpus/TARGET (ignored by git); crashes to
# fuzz/target/artifacts/TARGET, and the script fails.
set -euo pipefail
cd "$(dirname "$0")/.."
CARGO_FUZZ_VERSION=0.13.2
SECONDS_PER_TARGET="${1:-${AMF_FUZZ_SECONDS:-60}}"
TARGETS=(decode_request section_table decode_response)

if ! cargo fuzz --version 2>/dev/null | grep -q "$CARGO_FUZZ_VERSION"; then
  echo "==> installing cargo-fuzz $CARGO_FUZZ_VERSION"
  cargo install cargo-fuzz --version "=$CARGO_FUZZ_VERSION" --locked --quiet
fi
export RUSTC_BOOTSTRAP=1

echo "==> checking the seed corpus against the wire format"
cargo test --release --quiet --test fuzz_corpus

echo "==> building the fuzz targets (release, debug assertions, AddressSanitizer)"
(cd fuzz && cargo fuzz build -O)

status=0
for target in "${TARGETS[@]}"; do
  work="fuzz/target/corpus/$target"
  artifacts="fuzz/target/artifacts/$target"
  mkdir -p "$work" "$artifacts"
  echo "==> fuzzing $target for ${SECONDS_PER_TARGET}s"
  log="fuzz/target/$target.log"
  if (cd fuzz && cargo fuzz run -O "$target" "../$work" "corpus/$target" -- \
        -max_total_time="$SECONDS_PER_TARGET" -artifact_prefix="../$artifacts/" \
        -print_final_stats=1) >"$log" 2>&1; then
    runs=$(grep -Eo 'Done [0-9]+ runs in [0-9]+ second' "$log" | tail -1 || true)
    echo "    $target: ${runs:-done}, 0 crashes (corpus $(ls "$work" | wc -l) inputs)"
  else
    status=1
    echo "    $target: CRASH; see $log and $artifacts" >&2
    tail -40 "$log" >&2
  fi
done
exit $status
