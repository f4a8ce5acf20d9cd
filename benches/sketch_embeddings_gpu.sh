#!/usr/bin/env bash
# The GPU run of benches/sketch_embeddings.py (ACT and Diffusion Policy defaults, sketched
# all-parameter embeddings vs the last layer), for a machine with torch 2.11 (CUDA 13) and
# Python 3.12 but no network and no Rust toolchain.
#
#   bash benches/sketch_embeddings_gpu.sh WHEELS_DIR [OUT_DIR]
#
# WHEELS_DIR holds the pure-Python wheels LeRobot's policy classes need, made on a machine with
# network access by
#
#   grep -vE '^(#|torch==|triton==|nvidia-|cuda-|cmake==|mujoco==|metaworld==|glfw==|PyOpenGL==)' \
#       python/requirements-torch.txt | grep . > /tmp/gpu-reqs.txt
#   python3.12 -m pip download --no-deps --python-version 3.12 --platform manylinux_2_34_x86_64 \
#       --only-binary=:all: -d WHEELS_DIR -r /tmp/gpu-reqs.txt
#
# (lerobot 0.6.1, diffusers, draccus, einops, gymnasium, huggingface_hub, iceoryx2, torchvision,
# opencv-python-headless, ... pinned as in .venv-torch; the machine's own torch is used). They
# are installed into a throw-away target directory, so nothing of the machine changes. The
# selector part runs when target/release/amf-selector was carried too.
set -euo pipefail
cd "$(dirname "$0")/.."
wheels=${1:?usage: bash benches/sketch_embeddings_gpu.sh WHEELS_DIR [OUT_DIR]}
out=${2:-${OUT:-benches/results}}
site=$(mktemp -d)
python -m pip install --quiet --no-index --no-deps --target "$site" "$wheels"/*.whl
# The machine's torch (and numpy) come first: the carried wheels only add what is missing.
export PYTHONPATH="python:$(python -c 'import site; print(site.getsitepackages()[0])'):$site"
export HF_HUB_OFFLINE=1
python -c 'import torch; assert torch.cuda.is_available(), "no CUDA device"; print(torch.__version__, torch.cuda.get_device_name(0))'
selector=()
if [ -x target/release/amf-selector ]; then selector=(--selector); fi
python benches/sketch_embeddings.py --device cuda --rows 64 --repeats 5 \
    --widths 1024,8192 --max-grad-bytes $((8 * 2**30)) "${selector[@]}" \
    --out "$out/sketch_embeddings_gpu.json"
