#!/usr/bin/env bash
# LeRobot ACT / Diffusion embedding rows/s on the GPU machine (torch 2.11 CUDA 13, Python 3.12,
# no network, no Rust), run from the repository root. What the benchmark imports beyond the
# machine's own packages travels as the GPU site pack that benches/sketch_embeddings_gpu.sh packs:
#
#   bash benches/sketch_embeddings_gpu.sh pack  # here (network): .gpu-site.tar.xz, about 48 MB; carry it
#   bash benches/gpu_lerobot.sh                 # there: unpack it under /tmp, run
#   bash benches/gpu_lerobot.sh --policies act-small   # extra options go to the benchmark
#
# The pack is unpacked into a scratch folder behind the machine's own site-packages on the path,
# so the machine's torch wins and nothing of the machine changes; amf_selector comes from the
# tree. Without a pack, wheels carried under wheels/lerobot-gpu/ (benches/lerobot_gpu_wheels.txt)
# are installed offline into .venv-gpu instead. The JSON goes to $OUT (the device tool's output
# folder) if set, else benches/results/. AMF_DEVICE (default cuda) and AMF_PYTHON override.
set -euo pipefail
cd "$(dirname "$0")/.."
wheels=${AMF_WHEELS:-wheels/lerobot-gpu}
python=${AMF_PYTHON:-$(command -v python3.12 || command -v python3)}
venv=.venv-gpu
out_dir=${OUT:-benches/results}

pack=${AMF_SITE_PACK:-.gpu-site.tar.xz}
if [[ -f $pack ]]; then
  site=$(mktemp -d)
  tar -xJf "$pack" -C "$site"
  machine_site=$("$python" -c 'import site; print(site.getsitepackages()[0])')
  export PYTHONPATH="$machine_site:$site"
  run=$python
else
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
  run=$venv/bin/python
fi
[[ ${1:-} == --install-only ]] && exit 0

export PYTHONPATH=$PWD/python${PYTHONPATH:+:$PYTHONPATH} HF_HUB_OFFLINE=1
"$run" -c "import torch, amf_selector.lerobot; print('torch', torch.__version__,
    'cuda', torch.cuda.is_available() and torch.cuda.get_device_name(0))"
mkdir -p "$out_dir"
# 64x the CPU batches (the GPU is far from busy at the CPU's sizes); the timesteps-per-row study
# does not depend on the device and is measured by the CPU run.
"$run" benches/lerobot_embeddings.py --device "${AMF_DEVICE:-cuda}" --scale 64 \
  --chunk-rows 2048 --repeats 5 --no-k-study --out "$out_dir/lerobot_embeddings_gpu.json" "$@"
