"""Planner scaling: 500 / 1,000 / 2,000 synthetic aerial cameras over up to 1,000,000
anchors; seconds and peak memory of cells + visibility assignment + expansion. Each case runs
in its own process so its peak RSS is its own. One JSON line per case."""

import json
import resource
import subprocess
import sys
import time

import numpy as np


def case(n_cams: int, n_anchors: int):
    from planner.anchors import Levels
    from planner.cells import cell_of, split_cells
    from planner.plan import assign
    from planner.visibility import CameraSet

    rng = np.random.default_rng(0)
    side = int(np.sqrt(n_anchors * 0.8))
    L = 2000.0
    g = np.stack(np.meshgrid(np.linspace(-L / 2, L / 2, side), np.linspace(-L / 2, L / 2, side)), -1).reshape(-1, 2)
    ground = np.c_[g, 2 * np.sin(g[:, 0] / 90) * np.cos(g[:, 1] / 70)]
    nb = n_anchors - len(ground)
    roofs = np.c_[rng.uniform(-L / 2, L / 2, (nb, 2)), rng.uniform(3, 40, nb)]
    xyz = np.concatenate([ground, roofs])
    level = rng.integers(0, 3, len(xyz))
    lv = Levels(K=3, v0=4.0, fork=2, d_min=80, d_max=400)
    k = int(np.ceil(np.sqrt(n_cams * 0.8)))
    cams_R, cams_t = [], []
    xs = np.linspace(-L / 2 * 0.9, L / 2 * 0.9, k)
    for i in range(n_cams):
        if i < k * k and i < int(n_cams * 0.8):
            c = np.array([xs[i % k], xs[i // k], 150.0])
            f = np.array([0, 0, -1.0])
            up = np.array([0, 1.0, 0])
        else:
            c = np.r_[rng.uniform(-L / 2, L / 2, 2), 150.0]
            tgt = c + np.r_[rng.normal(size=2) * 100, -150]
            f = (tgt - c) / np.linalg.norm(tgt - c)
            up = np.array([0, 0, 1.0])
        r = np.cross(f, up)
        r /= np.linalg.norm(r)
        d = np.cross(f, r)
        R = np.stack([r, d, f])
        cams_R.append(R)
        cams_t.append(-R @ c)
    K = np.array([[1000.0, 0, 500], [0, 1000.0, 375], [0, 0, 1]])
    cs = CameraSet(
        np.stack([K] * n_cams), np.stack(cams_R), np.stack(cams_t), np.full(n_cams, 1000), np.full(n_cams, 750)
    )
    t0 = time.perf_counter()
    cells, lab = split_cells(cs.centers[:, :2], 4, 2)
    acell = cell_of(xyz[:, :2], cells)
    assigned, train = assign(cs, xyz, level, lv, acell, len(cells))
    dt = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "bench": "plan_scale",
                "cameras": n_cams,
                "anchors": len(xyz),
                "cells": len(cells),
                "seconds": round(dt, 2),
                "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                "cams_per_block": float(assigned.sum(0).mean()),
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    if len(sys.argv) == 3:
        case(int(sys.argv[1]), int(sys.argv[2]))
    else:
        for n, a in ((500, 250000), (1000, 500000), (2000, 1000000)):
            subprocess.run([sys.executable, "-m", "bench.plan_scale", str(n), str(a)], check=True)
