#!/usr/bin/env bash
# The main job on the embedded default: start the selector, rank a synthetic multi-task request
# from a real Python client over shared memory, print the ranking, stop the selector.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh

instance="demo-$$"
log=$(mktemp -t amf-selector-demo.XXXXXX.log)
echo "==> starting amf-selector serve --instance $instance (log: $log)"
target/release/amf-selector serve --instance "$instance" >"$log.out" 2>"$log" &
pid=$!
trap 'kill -TERM $pid 2>/dev/null || true; wait $pid 2>/dev/null || true' EXIT
for _ in $(seq 1 100); do grep -q '^ready' "$log.out" 2>/dev/null && break; sleep 0.1; done
grep -q '^ready' "$log.out" || { echo "selector did not start:"; cat "$log"; exit 1; }

.venv/bin/python -m amf_selector.examples.synthetic --instance "$instance" "$@"
