"""Ablation: the demo run (configs/demo.yaml: 2x2 blocks, 1,000 iterations, CPU)
once in full and once with each component switched off, every run through the CLI into its own
folder. One JSON line per variant: test PSNR / SSIM of the model and of the exported PLY, median
depth and normal error of the test renders against the ground-truth mesh (all pixels, and wall
pixels), mesh F-score at tau overall / walls / roofs + ground, Gaussians, wall time.

    .venv/bin/python -m bench.ablation                      # every variant (about 10 min each)
    .venv/bin/python -m bench.ablation --only full no_local --out /tmp/abl
    .venv/bin/python -m bench.ablation --only full --set train.lambda_local=0.05 --tag local005

Finished variants are reused from their run folders (delete one to train it again)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

VARIANTS = {
    "full": [],
    "no_appearance": ["train.appearance_dim=0"],
    "no_flatten": ["train.lambda_flatten=0"],
    "no_local": ["train.lambda_local=0"],
    "no_multiview": ["train.lambda_ncc=0", "train.lambda_geo=0"],
    "one_lod": None,  # one level at the full run's finest voxel: filled in from its plan
}


def geometry(run: Path) -> dict:
    """Median depth / normal error of the merged model's test renders against ray-cast ground
    truth, over all covered pixels and over wall pixels (GT normal within 20 deg of horizontal)."""
    import open3d as o3d
    import torch

    from core.config import load_config
    from core.scene import scene_from_config
    from merger.evaluate import WALL_MAX_NZ
    from merger.merge import load_merged
    from merger.tsdf import raycast_depth
    from planner.plan import load_plan
    from worker.views import plan_views

    cfg = load_config(run / "config.yaml")
    scene, plan = scene_from_config(cfg, check_images=False), load_plan(run)
    merged = load_merged(run / "merged" / "model.pt", cfg)
    gt = o3d.io.read_triangle_mesh(str(cfg.scene.gt_mesh))
    gt.transform(plan.T)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt))
    de, ne, dw, nw = [], [], [], []
    with torch.no_grad():
        for v in plan_views(scene, plan, scene.held_out(cfg.scene)):
            vm = v.viewmat.numpy().astype(np.float64)
            z, n = raycast_depth(rs, v.K.numpy().astype(np.float64), vm, v.width, v.height)
            out = merged.render(v)
            d, a = out.depth[..., 0].numpy(), out.alpha[..., 0].numpy()
            nr = out.normal.numpy()
            nr = nr / np.maximum(np.linalg.norm(nr, axis=-1, keepdims=True), 1e-12)
            ok = (z > 0) & (a > 0.5) & (d > 0)
            wall = ok & (np.abs((n @ vm[:3, :3])[..., 2]) <= WALL_MAX_NZ)  # GT normal in the aligned frame
            err = np.abs(d - z)
            ang = np.degrees(np.arccos(np.clip((nr * n).sum(-1), -1, 1)))
            de.append(err[ok])
            ne.append(ang[ok])
            dw.append(err[wall])
            nw.append(ang[wall])
    med = lambda x: round(float(np.median(np.concatenate(x))), 4) if sum(map(len, x)) else None
    return {
        "depth_err_m": med(de),
        "normal_err_deg": med(ne),
        "wall_depth_err_m": med(dw),
        "wall_normal_err_deg": med(nw),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help=f"variants to run (of {', '.join(VARIANTS)})")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra --set for every variant")
    ap.add_argument("--tag", default="", help="suffix of the run folders (for experiments with --set)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/giga_ablation"))
    ap.add_argument("--results", type=Path, default=None, help="append the JSON lines to this file")
    a = ap.parse_args()
    names = a.only or list(VARIANTS)
    for name in names:
        if name not in VARIANTS:
            sys.exit(f"--only: unknown variant {name!r} (known: {', '.join(VARIANTS)})")
    cli = [sys.executable, "-m", "orchestrator.cli"]
    subprocess.run(
        cli + ["demo-scene", str(ROOT / ".demo" / "scene")], cwd=ROOT, check=True, capture_output=True
    ) if not (ROOT / ".demo/scene/demo.json").exists() else None
    for name in names:
        sets = VARIANTS[name]
        if sets is None:  # one level of detail, as fine as the full run's finest
            full = a.out / f"full{a.tag}"
            if not (full / "plan" / "plan.json").is_file():
                subprocess.run(
                    cli
                    + ["plan", str(ROOT / "configs" / "demo.yaml"), "--out", str(full)]
                    + sum((["--set", s] for s in a.sets), []),
                    cwd=ROOT,
                    check=True,
                    capture_output=True,
                )
            lv = json.loads((full / "plan" / "plan.json").read_text())["levels"]
            sets = ["partition.levels=1", f"partition.v0={lv['v0'] / lv['fork'] ** (lv['K'] - 1)}"]
        run = a.out / f"{name}{a.tag}"
        t0 = time.perf_counter()
        p = subprocess.run(
            cli
            + ["run", str(ROOT / "configs" / "demo.yaml"), "--out", str(run), "-q"]
            + sum((["--set", s] for s in sets + a.sets), []),
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        if p.returncode != 0:
            sys.exit(f"{name}: run failed (exit {p.returncode}):\n{p.stdout[-2000:]}{p.stderr[-2000:]}")
        m = json.loads((run / "metrics.json").read_text())
        mm = m.get("mesh", {})
        r3 = lambda x: None if x is None else round(x, 3)
        row = {
            "bench": "ablation",
            "variant": name,
            "set": sets + a.sets,
            "iterations": 1000,
            "psnr": r3(m.get("psnr")),
            "ssim": r3(m.get("ssim")),
            "ply_psnr": r3(m.get("ply_psnr")),
            **geometry(run),
            "fscore": r3(mm.get("fscore@tau")),
            "fscore_walls": r3(mm.get("fscore@tau_walls")),
            "recall_walls": r3(mm.get("recall@tau_walls")),
            "fscore_flat": r3(mm.get("fscore@tau_flat")),
            "tau_m": r3(mm.get("tau")),
            "gaussians": m.get("gaussians"),
            "seconds": round(time.perf_counter() - t0, 1),
            "run": str(run),
        }
        print(json.dumps(row), flush=True)
        if a.results:
            with open(a.results, "a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
