#!/usr/bin/env bash
# The main job on the embedded default: the paper's didactic experiment. A GP policy on a 2D
# double integrator is fine-tuned round by round with demonstrations of the tasks the real
# selector picks (AMF) or a baseline picks; writes results/integrator/{results.json,success.png}
# and prints the AUC table. Extra arguments go to the demo (e.g. --full, --seeds 10, --help).
set -euo pipefail
cd "$(dirname "$0")/.."
# The integrator demo needs no torch: skip .venv-torch's ~5 GB unless asked for.
AMF_SETUP_TORCH="${AMF_SETUP_TORCH:-0}" bash scripts/setup.sh

export AMF_SELECTOR_BIN="$PWD/target/release/amf-selector"
exec .venv/bin/python -m amf_selector.demo.integrator --out results/integrator "$@"
