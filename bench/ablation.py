"""Geometry-loss ablation and block quality (issue 5): the demo scene as one block, trained on
the CPU with the demo config, with and without the local (depth-normal) and multi-view (NCC +
reprojection) losses. Test views, appearance off: PSNR, median absolute depth error (also as a
fraction of the scene's depth range) and median normal error against the ground-truth mesh.
One JSON line per variant. `--iterations N` overrides the demo's iteration count."""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main():
    import open3d as o3d
    from core.config import load_config
    from core.demo_scene import DemoSpec, write_demo_scene
    from core.scene import scene_from_config
    from merger.evaluate import geometry_errors
    from merger.tsdf import raycast_depth
    from orchestrator.stages import stage_plan
    from worker.checkpoint import load
    from worker.losses import psnr
    from worker.model import AnchorModel
    from worker.train import aligned_views, level_fn, render_view, train_block
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--out", default="/tmp/giga_ablation")
    args = ap.parse_args()
    if not (ROOT / ".demo/scene/demo.json").exists():
        write_demo_scene(ROOT / ".demo/scene", DemoSpec())
    cfg = load_config(ROOT / "configs" / "demo.yaml")
    cfg.partition.cells = (1, 1)
    if args.iterations:
        cfg.train.iterations = args.iterations
    torch.set_num_threads(2)
    out = Path(args.out)
    cfg.output = out
    scene = scene_from_config(cfg)
    plan = stage_plan(cfg, scene, out, quiet=True)
    gt = o3d.io.read_triangle_mesh(str(cfg.scene.gt_mesh))
    gt.transform(plan.T)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt))
    views = aligned_views(scene, plan.T, scene.test_indices(cfg.scene.test_every))
    gts = [raycast_depth(rs, v.K.numpy().astype(np.float64), v.viewmat.numpy().astype(np.float64), v.width, v.height)
           for v in views]
    allz = np.concatenate([z[z > 0] for z, _ in gts])
    depth_range = float(np.percentile(allz, 99) - np.percentile(allz, 1))
    for name, over in (("with_geometry_losses", {}),
                       ("without_geometry_losses", {"lambda_local": 0.0, "lambda_ncc": 0.0, "lambda_geo": 0.0})):
        c = cfg.model_copy(deep=True)
        for k, v in over.items():
            setattr(c.train, k, v)
        t0 = time.perf_counter()
        folder = out / name
        if (folder / "ckpt.pt").exists() and not (folder / "result.json").exists():
            (folder / "ckpt.pt").unlink()
        if not (folder / "result.json").exists():
            train_block(out / "plan", 0, scene, c, folder)
        secs = time.perf_counter() - t0
        ck = load(folder / "ckpt.pt")
        model = AnchorModel.from_state(ck["model"], c.train.feat_dim, c.train.n_offsets)
        lf = level_fn(plan.lv())
        ps, de, ne = [], [], []
        with torch.no_grad():
            for v, (z, n) in zip(views, gts):
                _, o = render_view(model, v, lf)
                ps.append(psnr(o.image, torch.from_numpy(scene.image(v.index))))
                g = geometry_errors(o, z, n)
                de.append(g["depth_abs"]); ne.append(g["normal_deg"])
        print(json.dumps({"bench": "ablation", "variant": name, "iterations": c.train.iterations,
                          "test_psnr": round(float(np.mean(ps)), 2), "depth_abs_m": round(float(np.median(de)), 4),
                          "depth_err_pct_of_range": round(100 * float(np.median(de)) / depth_range, 3),
                          "normal_err_deg": round(float(np.median(ne)), 2), "depth_range_m": round(depth_range, 2),
                          "train_seconds": round(secs, 1), "anchors": model.num_anchors}), flush=True)


if __name__ == "__main__":
    main()
