#!/usr/bin/env bash
# One call on a CUDA machine (its Python already has torch; never reinstall it): install the
# project without touching torch, run the gsplat-backend tests, time the renderer on CUDA.
set -uo pipefail
cd "$(dirname "$0")/.."
python -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
pip install -q --no-deps -e . && pip install -q gsplat==1.5.3 --no-deps pytest pydantic typer pyyaml 2>&1 | tail -2
python -m pytest -q tests/test_render.py -k "gsplat or matches" 2>&1 | tail -5
python - <<'PY'
import json, math, time, torch
from worker.render import rasterize
W, H, F = 320, 240, 300.0
for N in (20000, 100000):
    g = torch.Generator().manual_seed(0)
    z = torch.rand(N, generator=g) * 6 + 2
    means = torch.stack([(torch.rand(N, generator=g) - .5) * W / F * z, (torch.rand(N, generator=g) - .5) * H / F * z, z], -1)
    scales = torch.exp(torch.randn(N, 3, generator=g) * 0.3 + math.log(0.03))
    quats = torch.randn(N, 4, generator=g); opac = torch.sigmoid(torch.randn(N, generator=g)); feats = torch.rand(N, 7, generator=g)
    dev = torch.device("cuda")
    leaves = [x.to(dev).requires_grad_(True) for x in (means, quats, scales, opac, feats)]
    V, K = torch.eye(4, device=dev), torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]], device=dev)
    tgt = torch.rand(H, W, 7, device=dev)
    ts = []
    for i in range(20):
        torch.cuda.synchronize(); t = time.perf_counter()
        o = rasterize(*leaves, V, K, W, H, backend="gsplat")
        (o.image - tgt).abs().mean().backward(); torch.cuda.synchronize(); ts.append(time.perf_counter() - t)
    print(json.dumps({"bench": "render_gsplat", "N": N, "median_ms": round(sorted(ts[5:])[len(ts[5:]) // 2] * 1e3, 2),
                      "device": torch.cuda.get_device_name()}))
PY
