"""Renderer benchmark: forward + backward of an L1 loss, native CPU kernel vs the
pure-PyTorch reference (gsplat's projection + tiled PyTorch compositing) in the same run.
Prints one JSON line per case."""

import json
import math
import resource
import statistics
import time

import torch

from worker.render.rasterize import _CompositeCPU, project
from worker.render.reference import reference_composite_tiled, reference_project

W, H, F = 320, 240, 300.0


def workload(N, seed=0):
    g = torch.Generator().manual_seed(seed)
    # means uniform in the view frustum, z in [2, 8]
    z = torch.rand(N, generator=g) * 6 + 2
    x = (torch.rand(N, generator=g) - 0.5) * W / F * z
    y = (torch.rand(N, generator=g) - 0.5) * H / F * z
    means = torch.stack([x, y, z], -1)
    scales = torch.exp(torch.randn(N, 3, generator=g) * 0.3 + math.log(0.03))
    quats = torch.randn(N, 4, generator=g)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    opac = torch.sigmoid(torch.randn(N, generator=g))
    feats = torch.rand(N, 7, generator=g)
    target = torch.rand(H, W, 7, generator=g)
    return [means, quats, scales, opac, feats], target


def step(leaves, target, ours):
    V = torch.eye(4)
    K = torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    ps = [p.detach().clone().requires_grad_(True) for p in leaves]
    m, q, s, o, f = ps
    t0 = time.perf_counter()
    if ours:
        m2, cn, d, r, _, _ = project(m, q, s, V, K, W, H)
        img, _ = _CompositeCPU.apply(m2, cn, o, f, r, d, W, H, torch.get_num_threads())
    else:
        r, m2, d, cn = reference_project(m, q, s, V, K, W, H)
        img, _ = reference_composite_tiled(m2, cn, o, f, r, d, W, H)
    (img - target).abs().mean().backward()
    return time.perf_counter() - t0


def main():
    for N, reps, ref_reps in ((20000, 15, 3), (100000, 7, 1)):
        leaves, target = workload(N)
        step(leaves, target, True)
        ours = statistics.median(step(leaves, target, True) for _ in range(reps))
        ref = statistics.median(step(leaves, target, False) for _ in range(ref_reps))
        print(
            json.dumps(
                {
                    "bench": "render_cpu",
                    "N": N,
                    "width": W,
                    "height": H,
                    "channels": 7,
                    "threads": torch.get_num_threads(),
                    "ours_ms": round(ours * 1e3, 1),
                    "torch_reference_ms": round(ref * 1e3, 1),
                    "speedup": round(ref / ours, 1),
                    "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
