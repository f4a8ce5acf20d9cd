#!/usr/bin/env bash
# Packs what scripts/gpu_test.sh needs on a GPU machine that has no Rust toolchain: the release
# selector, the GPU benchmark and the test executables (stripped), the Python client and tests,
# the benchmarks, this script pair and the iceoryx2 wheel, as DIR/gpu_bundle.tar.gz.
#
#   bash scripts/gpu_bundle.sh DIR      # here (with cargo); then on the GPU machine:
#   mkdir b && tar -xzf DIR/gpu_bundle.tar.gz -C b && cd b && bash scripts/gpu_test.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/gpu_bundle.sh DIR}
mkdir -p "$out"
stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT

cargo build --release -p amf-selector --bin amf-selector --example gpu_bench --quiet
# The test executables, by name, from cargo's own list.
cargo test --release -p amf-selector --lib --test engine_reference --test service --no-run \
  --message-format=json 2>/dev/null |
  python3 -c '
import json, sys
for line in sys.stdin:
    msg = json.loads(line)
    if msg.get("reason") == "compiler-artifact" and msg.get("executable") and msg["profile"]["test"]:
        kind = msg["target"]["kind"][0]
        name = "lib" if kind == "lib" else msg["target"]["name"]
        print(name, msg["executable"])
' >"$stage/tests.txt"
mkdir -p "$stage/bin" "$stage/wheels"
strip -o "$stage/bin/amf-selector" target/release/amf-selector
strip -o "$stage/bin/gpu_bench" target/release/examples/gpu_bench
while read -r name exe; do
  strip -o "$stage/bin/test-$name" "$exe"
done <"$stage/tests.txt"
python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 \
  --implementation cp --platform manylinux_2_34_x86_64 -d "$stage/wheels" iceoryx2==0.10.0
cp -r python tests benches scripts "$stage/"
rm -rf "$stage/python/build" "$stage"/python/*.egg-info
find "$stage" -name __pycache__ -prune -exec rm -rf {} +
tar -czf "$out/gpu_bundle.tar.gz" -C "$stage" .
ls -la "$out/gpu_bundle.tar.gz"
