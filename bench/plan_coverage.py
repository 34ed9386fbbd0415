"""GigaGS's visibility assignment against VastGaussian's 25 % rule on the demo scene (2x2 cells):
per rule and cell, the fraction of core anchors seen by >= 3 assigned cameras, cameras per block
and time. One JSON line per rule."""

import json
import time
from pathlib import Path

import numpy as np

from core.config import PartitionCfg
from core.demo_scene import DemoSpec, write_demo_scene
from core.scene import load_scene
from planner.plan import camera_set, make_plan
from planner.visibility import AnchorGrid, buffer_scale, visible_anchors


def vast_rule(cams, xyz, anchor_cell, n_cells, core_label, ratio=0.25):
    """Camera joins a cell when the cell's projected 3D box covers >= ratio of the image."""
    out = np.zeros((len(cams), n_cells), bool)
    for k in range(n_cells):
        p = xyz[anchor_cell == k]
        lo, hi = p.min(0), p.max(0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        for c in range(len(cams)):
            Xc = corners @ cams.R[c].T + cams.t[c]
            if (Xc[:, 2] <= 0).any():
                continue
            uv = (Xc @ cams.K[c].T)[:, :2] / Xc[:, 2:3]
            w, h = cams.width[c], cams.height[c]
            x0, x1 = np.clip([uv[:, 0].min(), uv[:, 0].max()], 0, w)
            y0, y1 = np.clip([uv[:, 1].min(), uv[:, 1].max()], 0, h)
            out[c, k] = (x1 - x0) * (y1 - y0) >= ratio * w * h
    out[np.arange(len(cams)), core_label] = True
    return out


def main():
    scene_dir = Path(".demo/scene")
    if not (scene_dir / "demo.json").exists():
        write_demo_scene(scene_dir, DemoSpec())
    s = load_scene(scene_dir / "sparse" / "0", scene_dir / "images")
    t0 = time.perf_counter()
    plan, arrays, ex = make_plan(s, PartitionCfg(cells=(2, 2)))
    t_giga = time.perf_counter() - t0
    cams = camera_set(s, plan.T)
    xyz, level, acell = ex["xyz"], ex["level"], ex["anchor_cell"]
    n = len(plan.blocks)
    seen_by = [set() for _ in range(len(cams))]
    grid = AnchorGrid(xyz, plan.lv().voxel(level))
    for c, idx, _ in visible_anchors(cams, grid, buffer_scale(cams, xyz, plan.levels.v0)):
        seen_by[c] = idx
    giga = ex["assigned"].copy()
    giga[np.arange(len(cams)), ex["cam_label"]] = True
    t0 = time.perf_counter()
    vast = vast_rule(cams, xyz, acell, n, ex["cam_label"])
    t_vast = time.perf_counter() - t0
    for name, A, t in (("gigags_visibility", giga, t_giga), ("vastgaussian_25pct", vast, t_vast)):
        cov = []
        for k in range(n):
            cnt = np.zeros(len(xyz), np.int64)
            for c in np.where(A[:, k])[0]:
                cnt[seen_by[c]] += 1
            core = acell == k
            cov.append(float((cnt[core] >= 3).mean()))
        print(
            json.dumps(
                {
                    "bench": "plan_coverage",
                    "rule": name,
                    "coverage_ge3_per_cell": [round(x, 3) for x in cov],
                    "cameras_per_block": A.sum(0).tolist(),
                    "seconds": round(t, 3),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
