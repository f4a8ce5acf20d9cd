#!/usr/bin/env bash
# The GPU run of benches/sketch_embeddings.py: rows/s of LeRobot ACT's and Diffusion Policy's
# default configurations, last layer vs all parameters CountSketched to k = 1,024 and 8,192, on a
# machine with torch 2.11 (CUDA 13) and Python 3.12 but no network and no Rust toolchain.
#
#   bash benches/sketch_embeddings_gpu.sh pack        # here: network and .venv-torch
#   bash benches/sketch_embeddings_gpu.sh run OUT_DIR # there, from the repository root
#
# `pack` downloads the wheels of benches/sketch_embeddings_gpu_wheels.txt (LeRobot 0.6.1 and what
# importing its policies needs beyond what the GPU image has: torch, torchvision, pillow, numpy,
# scipy, transformers, tokenizers, accelerate, huggingface_hub, safetensors), installs them into
# a scratch directory and packs it as .gpu-site.tar.xz (about 40 MB, ignored by git: carry it).
# `run` unpacks it under /tmp and runs the benchmark with the machine's own torch first on the
# path, so nothing of the machine changes. The selector's side of the cost (its time on rows of
# each width) is CPU work, measured by the CPU run; it needs no GPU and is not repeated here.
set -euo pipefail
cd "$(dirname "$0")/.."
pack=.gpu-site.tar.xz
case "${1:-}" in
pack)
    py=${PYTHON:-.venv-torch/bin/python}
    scratch=$(mktemp -d)
    trap 'rm -rf "$scratch"' EXIT
    "$py" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        -d "$scratch/wheels" -r benches/sketch_embeddings_gpu_wheels.txt
    "$py" -m pip install --quiet --no-index --no-deps --no-compile --target "$scratch/site" \
        "$scratch"/wheels/*.whl
    tar -cJf "$pack" -C "$scratch/site" .
    ls -l "$pack"
    ;;
run)
    out=${2:?usage: bash benches/sketch_embeddings_gpu.sh run OUT_DIR}
    source benches/_gpu_site.sh
    use_gpu_site "$pack" python
    export PYTHONUNBUFFERED=1
    python -c 'import torch; assert torch.cuda.is_available(), "no CUDA device"; print(torch.__version__, torch.cuda.get_device_name(0))'
    mkdir -p "$out"
    python benches/sketch_embeddings.py --device cuda --rows 64 --repeats 3 \
        --widths 1024,8192 --max-grad-bytes $((8 * 2**30)) --out "$out/sketch_embeddings_gpu.json"
    ;;
*)
    echo "usage: bash benches/sketch_embeddings_gpu.sh pack | run OUT_DIR" >&2
    exit 2
    ;;
esac
