#!/usr/bin/env bash
# A one-minute look at why the GPU paths fail on a GPU machine, from an unpacked bundle of
# scripts/gpu_bundle.sh (DIR, default /tmp/b): a selector with engine.device = "cuda" and its log
# at debug ranks one small request (the log names the GPU error the answer only calls
# gpu_error), then torch copies device rows into shared memory registered with CUDA in full, in
# part and not at all (the copy benchmark's plain copy failed with "invalid argument" after the
# segment had been registered, 2026-12-23).
#
#   bash scripts/gpu_diag.sh [DIR]
set -u
b=${1:-/tmp/b}
[ -x "$b/bin/amf-selector" ] || { echo "no $b/bin/amf-selector: unpack scripts/gpu_bundle.sh's tarball there" >&2; exit 2; }
python3 -c "import iceoryx2" 2>/dev/null || [ -d /tmp/amf-site ] || python3 -m pip install -q --no-index --no-deps --target /tmp/amf-site "$b"/wheels/*.whl
site=$(python3 -c 'import site; print(site.getsitepackages()[0])')
export LD_LIBRARY_PATH=$site/nvidia/cu13/lib:${LD_LIBRARY_PATH:-}
ls $site/nvidia/cu13/lib | head -40
printf '[engine]\ndevice = "cuda"\n' > /tmp/cuda.toml
RUST_LOG=debug RUST_BACKTRACE=1 "$b/bin/amf-selector" serve --instance diag --config /tmp/cuda.toml > /tmp/sel.log 2>&1 &
sleep 3
PYTHONPATH=/tmp/amf-site:$PWD/python timeout 60 python3 -c "
import numpy as np, amf_selector
rng = np.random.default_rng(0)
with amf_selector.Client(instance='diag') as c:
    r = c.rank(targets=rng.standard_normal((64, 16), dtype=np.float32),
               candidates=rng.standard_normal((20, 16), dtype=np.float32), candidate_block=np.arange(20, dtype=np.uint32),
               block_task=np.arange(20, dtype=np.uint32) % 4, objective='amf', batch_size=2)
    print(r)
" 2>&1 | tail -15
kill %1; sleep 1; grep -v "^$" /tmp/sel.log | tail -40
echo "== torch D2H into registered shm (full / partial registration)"
timeout 60 python3 - <<'PY' 2>&1 | tail -20
import mmap, os, numpy as np, torch
n = 64 << 20
fd = os.open('/dev/shm/diag_seg', os.O_CREAT | os.O_RDWR); os.ftruncate(fd, n)
m = mmap.mmap(fd, n); a = np.frombuffer(m, dtype=np.float32)
src = torch.ones(a.size, device='cuda')
cr = torch.cuda.cudart()
ptr = a.ctypes.data
for label, size in (('none', 0), ('partial', n // 2), ('full', n)):
    if size:
        print(label, 'register', cr.cudaHostRegister(ptr, size, 0))
    t = torch.from_numpy(a)
    for what, sl in (('first half', slice(0, a.size // 2)), ('all', slice(None))):
        try:
            t[sl].copy_(src[sl]); torch.cuda.synchronize(); print(label, what, 'ok')
        except Exception as e:
            print(label, what, 'FAILED', str(e).splitlines()[0])
    if size:
        print(label, 'unregister', cr.cudaHostUnregister(ptr))
PY
