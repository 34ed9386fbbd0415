"""Memory-bounded TSDF: fuse exact depth frames of the demo scene's ground-truth mesh at
a voxel size whose single grid needs more than the budget; the tiled fusion must stay under the
budget in peak RSS. The single grid is run too (in its own process) and the two meshes compared.
One JSON line per mode, then one with the comparison."""

import json
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np

VOXEL, BUDGET = 0.03, 1500


def frames():
    import open3d as o3d

    from core.demo_scene import DemoSpec, write_demo_scene
    from core.scene import load_scene
    from merger.tsdf import frames_from_mesh

    d = Path(".demo/scene")
    if not (d / "demo.json").exists():
        write_demo_scene(d, DemoSpec())
    s = load_scene(d / "sparse" / "0", d / "images")
    mesh = o3d.io.read_triangle_mesh(str(d / "gt_mesh.ply"))
    return frames_from_mesh(mesh, s.cameras)


def mode(name):
    import open3d as o3d

    from merger.tsdf import _points, block_bytes, estimate_blocks, fuse

    fr = frames()
    trunc = 4 * VOXEL
    pts = np.concatenate([_points(f) for f in fr])
    need_mb = estimate_blocks(pts, VOXEL, trunc) * block_bytes(VOXEL) / 2**20
    budget = BUDGET if name == "tiled" else 10**6
    mesh, st = fuse(fr, VOXEL, trunc, budget, depth_max=200.0)
    o3d.io.write_triangle_mesh(f"/tmp/tsdf_{name}.ply", mesh)
    print(
        json.dumps(
            {
                "bench": "tsdf_budget",
                "mode": name,
                "voxel": VOXEL,
                "budget_mb": budget if name == "tiled" else None,
                "single_grid_estimate_mb": round(need_mb),
                "tiles": st["tiles"],
                "triangles": len(mesh.triangles),
                "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
            }
        ),
        flush=True,
    )


def compare():
    import open3d as o3d

    from merger.evaluate import _dist_to_mesh, sample_mesh

    a = o3d.io.read_triangle_mesh("/tmp/tsdf_tiled.ply")
    b = o3d.io.read_triangle_mesh("/tmp/tsdf_single.ply")
    pa, pb = sample_mesh(a, 200000), sample_mesh(b, 200000)
    tau = 0.1 * VOXEL
    p = float((_dist_to_mesh(b, pa) < tau).mean())
    r = float((_dist_to_mesh(a, pb) < tau).mean())
    print(
        json.dumps(
            {
                "bench": "tsdf_budget",
                "compare": "tiled_vs_single",
                "tau": tau,
                "precision": p,
                "recall": r,
                "fscore": 2 * p * r / (p + r),
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    if len(sys.argv) > 1:
        mode(sys.argv[1]) if sys.argv[1] != "compare" else compare()
    else:
        for m in ("tiled", "single", "compare"):
            subprocess.run([sys.executable, "-m", "bench.tsdf_budget", m], check=True)
