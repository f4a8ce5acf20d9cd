#!/usr/bin/env bash
# The GPU run of amf_selector.gpu on a machine with torch (CUDA), JAX (CUDA) and CuPy but no Rust
# and no network: the bandwidth benchmark (benches/gpu_copy.py), then the GPU tests of the copy
# into a registered loan. Run from anywhere; it works from the repository root.
#
#   AMF_SELECTOR_BIN=path/to/amf-selector AMF_WHEELS=dir/with/iceoryx2-wheel bash benches/gpu_copy.sh
#
# AMF_SELECTOR_BIN: the release binary built elsewhere (default target/release/amf-selector).
# AMF_WHEELS: a folder with the iceoryx2 0.10.0 wheel, installed offline into /tmp/amf-site when
# the machine's Python lacks iceoryx2 (`pip download --no-deps --only-binary=:all:
# --python-version 3.12 --platform manylinux_2_34_x86_64 iceoryx2==0.10.0`). The JSON and logs
# go to $OUT if set (the device tool's output folder), else benches/results/ (JSON) and /tmp.
# BENCH_S / TEST_S bound each step (seconds).
set -u
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false PYTEST_DISABLE_PLUGIN_AUTOLOAD=1
export AMF_SELECTOR_BIN=${AMF_SELECTOR_BIN:-$PWD/target/release/amf-selector}
python=${AMF_PYTHON:-python3}
json_dir=${OUT:-benches/results}
log_dir=${OUT:-/tmp}
site=/tmp/amf-site
if ! "$python" -c "import iceoryx2" 2>/dev/null; then
  shopt -s nullglob
  wheels=("${AMF_WHEELS:-wheels}"/iceoryx2-*.whl)
  ((${#wheels[@]})) || { echo "no iceoryx2 and no wheel under ${AMF_WHEELS:-wheels}" >&2; exit 1; }
  "$python" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" \
    "${wheels[@]}" || exit 1
fi
export PYTHONPATH=$site:$PWD/python${PYTHONPATH:+:$PYTHONPATH}
[[ -x $AMF_SELECTOR_BIN ]] || { echo "no selector binary at $AMF_SELECTOR_BIN" >&2; exit 1; }
{
  nvidia-smi --query-gpu=name,driver_version,pcie.link.gen.current,pcie.link.width.current,pcie.link.gen.max,pcie.link.width.max --format=csv
  df -h /dev/shm; nproc; uptime
  "$python" -c "import sys, torch, jax, cupy, numpy, pytest; print(sys.version.split()[0], 'torch', torch.__version__, 'jax', jax.__version__, jax.default_backend(), 'cupy', cupy.__version__, 'numpy', numpy.__version__, 'pytest', pytest.__version__)"
} 2>&1 | tee "$log_dir/gpu_copy_env.txt"

mkdir -p "$json_dir"
timeout "${BENCH_S:-240}" "$python" benches/gpu_copy.py --repeats 7 \
  --out "$json_dir/gpu_copy.json" ${BENCH_ARGS:-} 2>"$log_dir/gpu_copy_bench.log" >/dev/null
bench_rc=$?
echo "bench rc=$bench_rc"
grep -v "^  " "$log_dir/gpu_copy_bench.log" | tail -30

timeout "${TEST_S:-200}" "$python" -m pytest -p no:cacheprovider -q -rs -s \
  tests/torch/test_gpu_copy.py tests/torch/test_gpu_copy_jax.py tests/torch/test_gpu_copy_cpu.py \
  tests/python/test_gpu_segments.py tests/python/test_gpu_pinned_copy.py \
  >"$log_dir/gpu_copy_pytest.log" 2>&1
test_rc=$?
echo "pytest rc=$test_rc"
tail -30 "$log_dir/gpu_copy_pytest.log"
exit $((bench_rc || test_rc))
