#!/usr/bin/env bash
# LeRobot ACT / Diffusion embedding rows/s on the GPU machine (torch 2.11 CUDA 13, Python 3.12,
# no network, no Rust): run from the repository root with the wheels of
# benches/lerobot_gpu_wheels.txt carried under wheels/lerobot-gpu/.
#
#   bash benches/gpu_lerobot.sh                 # install what is missing into .venv-gpu, run
#   bash benches/gpu_lerobot.sh --install-only  # only install (e.g. a first call carrying opencv)
#   bash benches/gpu_lerobot.sh --policies act-small   # extra options go to the benchmark
#
# .venv-gpu sees the machine's torch (--system-site-packages); the carried wheels go in offline
# without dependencies (the list is the benchmark's whole import closure); amf_selector comes
# from the tree (PYTHONPATH). The JSON goes to $OUT (the device tool's output folder) if set,
# else benches/results/. AMF_DEVICE (default cuda) and AMF_PYTHON (default python3.12) override.
set -euo pipefail
cd "$(dirname "$0")/.."
wheels=${AMF_WHEELS:-wheels/lerobot-gpu}
python=${AMF_PYTHON:-$(command -v python3.12 || command -v python3)}
venv=.venv-gpu
out_dir=${OUT:-benches/results}

if [[ ! -x $venv/bin/python ]]; then
  "$python" -c "import torch" || { echo "no torch for $python: set AMF_PYTHON" >&2; exit 1; }
  "$python" -m venv --system-site-packages "$venv"
fi
shopt -s nullglob
carried=("$wheels"/*.whl)
if ((${#carried[@]})); then
  echo "==> installing ${#carried[@]} carried wheel(s) into $venv (offline, --no-deps)"
  "$venv/bin/python" -m pip install --no-index --no-deps --disable-pip-version-check -q "${carried[@]}"
fi
[[ ${1:-} == --install-only ]] && exit 0

export PYTHONPATH=$PWD/python${PYTHONPATH:+:$PYTHONPATH} HF_HUB_OFFLINE=1
"$venv/bin/python" -c "import torch, amf_selector.lerobot; print('torch', torch.__version__,
    'cuda', torch.cuda.is_available() and torch.cuda.get_device_name(0))"
mkdir -p "$out_dir"
# 64x the CPU batches (the GPU is far from busy at the CPU's sizes); the timesteps-per-row study
# does not depend on the device and is measured by the CPU run.
"$venv/bin/python" benches/lerobot_embeddings.py --device "${AMF_DEVICE:-cuda}" --scale 64 \
  --chunk-rows 2048 --repeats 5 --no-k-study --out "$out_dir/lerobot_embeddings_gpu.json" "$@"
