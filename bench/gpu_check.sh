#!/usr/bin/env bash
# The CUDA check, in one call of at most 8 minutes on a machine with PyTorch (CUDA), nvcc, ninja,
# numpy and OpenCV, no internet and none of our other packages (no ray, open3d, pycolmap, rerun).
#
# Prepare on the CPU machine (writes the git-ignored bench/gpu_bundle/: the demo scene as plain
# arrays + images, its plan, and the wheels; the exact `pip download` command is in the header of
# bench/gpu_bundle.py):
#     .venv/bin/python -m bench.gpu_bundle pack
# Run on the GPU machine with bench/gpu_bundle carried along:
#     bash bench/gpu_check.sh            # prints one JSON line per measurement
#
# Steps: install the wheels into a private folder (torch is never touched); compile gsplat's CUDA
# code (timed: it builds on first use); the renderer tests incl. native-vs-gsplat; a checkpoint
# round trip CPU <-> CUDA; a demo block for 2,000 iterations on CUDA, and 200 iterations on CUDA
# and on 2 CPU threads (speed ratio and PSNR at equal iterations); full training iterations on a
# 1152x864 view with about 1,000,000 decoded Gaussians.
set -uo pipefail
cd "$(dirname "$0")/.."
B=bench/gpu_bundle
DEPS=${GIGA_DEPS:-/tmp/giga-deps}
[ -d "$B/wheels" ] || { echo "no $B/wheels: run '.venv/bin/python -m bench.gpu_bundle pack' on the CPU machine and carry $B" >&2; exit 2; }
python - <<'PY'
import json, torch
print(json.dumps({"bench": "gpu_env", "torch": torch.__version__, "cuda": torch.version.cuda,
                  "available": torch.cuda.is_available(),
                  "device": torch.cuda.get_device_name() if torch.cuda.is_available() else None}), flush=True)
PY
t0=$(date +%s)
python -m pip install -q --no-index --no-deps --target "$DEPS" "$B"/wheels/*.whl 2>&1 | tail -2
export PYTHONPATH="$PWD:$DEPS${PYTHONPATH:+:$PYTHONPATH}"
export MAX_JOBS=${MAX_JOBS:-$(nproc)}
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-$(python -c "import torch; print('%d.%d' % torch.cuda.get_device_capability())")}
echo "{\"bench\": \"install\", \"seconds\": $(( $(date +%s) - t0 ))}"
t0=$(date +%s)
timeout 330 python -c "from gsplat.cuda._backend import _C; assert _C is not None" 2>&1 | tail -3
echo "{\"bench\": \"gsplat_compile\", \"rc\": $?, \"seconds\": $(( $(date +%s) - t0 )), \"arch\": \"$TORCH_CUDA_ARCH_LIST\"}"
timeout 120 python -m pytest -q -p no:cacheprovider tests/test_render.py 2>&1 | tail -4
timeout 120 python -m bench.gpu_train roundtrip
timeout 200 python -m bench.gpu_train demo --device cuda --iterations 2000
timeout 60 python -m bench.gpu_train demo --device cuda --iterations 200
timeout 120 python -m bench.gpu_train demo --device cpu --threads 2 --iterations 200
timeout 120 python -m bench.gpu_train synthetic --device cuda --width 1152 --height 864 --gaussians 1000000 --iterations 60
