#!/usr/bin/env bash
# LeRobot ACT / Diffusion embedding rows/s on the GPU machine (torch 2.11 CUDA 13, Python 3.12,
# no network, no Rust), run from the repository root. What the benchmark imports beyond the
# machine's own packages travels as the GPU site pack that benches/sketch_embeddings_gpu.sh packs:
#
#   bash benches/sketch_embeddings_gpu.sh pack  # here (network): .gpu-site.tar.xz, about 48 MB; carry it
#   bash benches/gpu_lerobot.sh                 # there: unpack it under /tmp, run
#   bash benches/gpu_lerobot.sh --policies act-small   # extra options go to the benchmark
#
# The pack is unpacked into a scratch folder behind the machine's own site-packages on the path
# (benches/_gpu_site.sh), so the machine's torch wins and nothing of the machine changes;
# amf_selector comes from the tree. The JSON goes to $OUT (the device tool's output folder) if
# set, else benches/results/. AMF_SITE_PACK (default .gpu-site.tar.xz), AMF_DEVICE (default
# cuda) and AMF_PYTHON override.
set -euo pipefail
cd "$(dirname "$0")/.."
source benches/_gpu_site.sh
run=${AMF_PYTHON:-$(command -v python3.12 || command -v python3)}
out_dir=${OUT:-benches/results}
use_gpu_site "${AMF_SITE_PACK:-.gpu-site.tar.xz}" "$run"

"$run" -c "import torch, amf_selector.lerobot; print('torch', torch.__version__,
    'cuda', torch.cuda.is_available() and torch.cuda.get_device_name(0))"
mkdir -p "$out_dir"
# 64x the CPU batches (the GPU is far from busy at the CPU's sizes); the timesteps-per-row study
# does not depend on the device and is measured by the CPU run.
"$run" benches/lerobot_embeddings.py --device "${AMF_DEVICE:-cuda}" --scale 64 \
  --chunk-rows 2048 --repeats 5 --no-k-study --out "$out_dir/lerobot_embeddings_gpu.json" "$@"
