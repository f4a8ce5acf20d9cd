# Sourced by the GPU benchmark scripts (benches/gpu_lerobot.sh, benches/sketch_embeddings_gpu.sh):
# puts the GPU site pack (`bash benches/sketch_embeddings_gpu.sh pack`: LeRobot and what
# importing it needs beyond the GPU machine's own packages) on the Python path.
#
#   use_gpu_site PACK PYTHON   # unpack PACK under /tmp; PYTHONPATH = the tree's python/, then
#                              # PYTHON's own site-packages (its torch wins), then the pack
use_gpu_site() {
  local pack=$1 python=$2
  [[ -f $pack ]] || { echo "no $pack: run 'bash benches/sketch_embeddings_gpu.sh pack' where there is network, and carry it" >&2; return 2; }
  local site machine_site
  site=$(mktemp -d)
  tar -xJf "$pack" -C "$site"
  machine_site=$("$python" -c 'import site; print(site.getsitepackages()[0])')
  export PYTHONPATH="$PWD/python:$machine_site:$site" HF_HUB_OFFLINE=1
}
