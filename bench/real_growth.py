"""Where did the anchors grow? For finished `bench/real.py` runs, one training view of the merged
model: its render, and how many anchors project into each 16x16-pixel cell of it. Prints one JSON
line per run (PSNR of the view, anchors per cell where the photo is textured, 7x7 luma deviation
> 0.05 as in `real_diagnose.py`, and elsewhere) and draws photo | render | anchor density per run.

    .venv/bin/python bench/real_growth.py d3000 md3000 --view DJI_0019.JPG
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CELL = 16


def anchors_per_cell(merged, v, level_of) -> np.ndarray:
    """[H/CELL, W/CELL] count of the anchors the view renders, by the cell their centre falls in."""
    H, W = v.height, v.width
    cnt = np.zeros((-(-H // CELL), -(-W // CELL)))
    for _, m in merged.blocks:
        idx = m.visible_anchors(v.center, v.viewmat, v.K, v.width, v.height, level_of)
        pc = m.xyz[idx] @ v.viewmat[:3, :3].T + v.viewmat[:3, 3]
        u = (v.K[0, 0] * pc[:, 0] / pc[:, 2] + v.K[0, 2]).numpy()
        w = (v.K[1, 1] * pc[:, 1] / pc[:, 2] + v.K[1, 2]).numpy()
        ok = (u >= 0) & (u < W) & (w >= 0) & (w < H)
        np.add.at(cnt, ((w[ok] // CELL).astype(int), (u[ok] // CELL).astype(int)), 1)
    return cnt


def main(argv=None) -> list[dict]:
    import cv2
    import torch

    from bench.real import local_std, psnr_np
    from core.config import load_config
    from core.scene import scene_from_config
    from merger.merge import load_merged
    from planner.plan import Plan
    from worker.train import level_fn, plan_views

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tags", nargs="+", help="runs' --tag")
    ap.add_argument("--view", default="DJI_0019.JPG", help="a photo of the flight")
    ap.add_argument("--out", default="/tmp/giga_real", help="bench/real.py's --out")
    ap.add_argument("--picture", default=str(ROOT / "bench" / "results" / "real_growth.png"))
    args = ap.parse_args(argv)
    out, rows, density = [], [], []
    for tag in args.tags:
        run = Path(args.out) / tag
        cfg = load_config(run.parent / f"{tag}.yaml")
        scene = scene_from_config(cfg)
        plan = Plan.model_validate_json((run / "plan" / "plan.json").read_text())
        merged = load_merged(run / "merged" / "model.pt", cfg)
        i = next(k for k, c in enumerate(scene.cameras) if c.name == args.view)
        v = plan_views(scene, plan, [i])[0]
        with torch.no_grad():
            img = merged.render(v).image.clamp(0, 1).numpy()
        photo = scene.image(i).astype(np.float32)
        cnt = anchors_per_cell(merged, v, level_fn(merged.levels))
        textured = local_std(photo @ np.array([0.299, 0.587, 0.114], np.float32)) > 0.05
        cell_textured = cv2.resize(textured.astype(np.float32), cnt.shape[::-1], interpolation=cv2.INTER_AREA) > 0.5
        line = {
            "case": "brighton_growth",
            "tag": tag,
            "view": args.view,
            "psnr": round(psnr_np(img, photo, np.ones(textured.shape, bool)), 2),
            "anchors": merged.num_anchors,
            "per_cell_textured": np.percentile(cnt[cell_textured], [10, 50, 90]).round(1).tolist(),
            "per_cell_rest": np.percentile(cnt[~cell_textured], [10, 50, 90]).round(1).tolist(),
        }
        print(json.dumps(line), flush=True)
        out.append(line)
        rows.append((tag, photo, img))
        density.append(cnt)
    top = max(float(np.percentile(np.concatenate([d.ravel() for d in density]), 95)), 1.0)
    strips = []
    for (tag, photo, img), cnt in zip(rows, density):
        H, W = photo.shape[:2]
        d = cv2.resize((np.clip(cnt / top, 0, 1) * 255).astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
        heat = cv2.applyColorMap(d, cv2.COLORMAP_VIRIDIS)
        strip = np.concatenate(
            [(photo[..., ::-1] * 255).astype(np.uint8), (img[..., ::-1] * 255).astype(np.uint8), heat], 1
        )
        cv2.putText(
            strip,
            f"{tag}: photo | render | anchors per {CELL}px cell (0 to {top:.0f})",
            (6, 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        strips.append(strip)
    Path(args.picture).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(args.picture, np.concatenate(strips, 0))
    return out


if __name__ == "__main__":
    main()
