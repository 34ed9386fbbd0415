"""Where do Brighton's held-out views lose? Reads a finished `bench/real.py` run folder and prints
one JSON line per test view, over the pixels a training photo sees:

- forest against the rest: PSNR where the photo is textured (7x7 luma deviation > 0.05) and
  elsewhere;
- scale: PSNR with photo and render both blurred (a 4-pixel Gaussian), and with the best shift
  of the render within 3 pixels per 24-pixel window (displaced detail vs. missing detail);
- certainty: PSNR of the render alone blurred by 1-3 pixels against the photo (a render that
  draws a texture it cannot know gains from blurring), and both images' contrast in the forest;
- bands: the photo blurred by 2-16 pixels against itself (what a render right at every scale
  coarser than that and drawing nothing finer would score), and the render with its scales
  coarser than that swapped for the photo's (what its finer detail is worth: if no more than the
  photo's blur alone, the render's fine detail is not the photo's);
- view dependence: PSNR with the decoders fed the nearest training camera's view direction, or
  straight down, instead of the true one.

    .venv/bin/python bench/real_diagnose.py def1500            # /tmp/giga_real/def1500
    .venv/bin/python bench/real_diagnose.py RUN --out DIR
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def psnr_where(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    e = ((a - b) ** 2).mean(-1)[m].mean()
    return round(float(10 * np.log10(1 / max(float(e), 1e-12))), 2)


def best_shift_psnr(render: np.ndarray, photo: np.ndarray, m: np.ndarray, r: int = 3, win: int = 24) -> float:
    """PSNR when each window may shift the render by up to `r` pixels (the best shift per pixel's
    window-averaged error)."""
    import cv2

    best = np.full(render.shape[:2], np.inf, np.float32)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            sh = np.roll(np.roll(render, dy, 0), dx, 1)
            best = np.minimum(best, cv2.GaussianBlur(((sh - photo) ** 2).mean(-1).astype(np.float32), (0, 0), win / 3))
    return round(float(10 * np.log10(1 / max(float(best[m].mean()), 1e-12))), 2)


def main(argv=None) -> list[dict]:
    import cv2
    import torch

    from bench.real import seen_by_training, textured
    from core.config import load_config
    from core.scene import scene_from_config
    from merger.merge import load_merged
    from planner.plan import Plan
    from worker.model import AnchorModel
    from worker.train import plan_views

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tag", help="the run's --tag")
    ap.add_argument("--out", default="/tmp/giga_real", help="bench/real.py's --out")
    args = ap.parse_args(argv)
    run = Path(args.out) / args.tag
    cfg = load_config(run.parent / f"{args.tag}.yaml")
    scene = scene_from_config(cfg)
    plan = Plan.model_validate_json((run / "plan" / "plan.json").read_text())
    test = scene.held_out(cfg.scene)
    train = [i for i in range(len(scene.cameras)) if i not in set(test)]
    merged = load_merged(run / "merged" / "model.pt", cfg)
    views = {v.index: v for v in plan_views(scene, plan, range(len(scene.cameras)))}
    original = AnchorModel._mlp_input
    direction = {"centre": None}

    def fed(self, idx, cam_center):  # the decoders' view direction, swapped at will
        c = direction["centre"]
        if c is None:
            return original(self, idx, cam_center)
        if isinstance(c, str):  # straight down the aligned frame's z
            d = torch.zeros(len(idx), 3)
            d[:, 2] = -1
            return torch.cat([self.anchor_feat[idx], d], -1)
        return original(self, idx, c)

    def render(v, centre=None):
        direction["centre"] = centre
        try:
            with torch.no_grad():
                o = merged.render(v)
        finally:
            direction["centre"] = None
        dep = o.depth[..., 0].numpy().copy()
        dep[o.alpha[..., 0].numpy() < 0.5] = 0
        return o.image.clamp(0, 1).numpy().astype(np.float32), dep

    AnchorModel._mlp_input = fed
    out = []
    try:
        for i in test:
            v = views[i]
            photo = scene.image(i).astype(np.float32)
            img, dep = render(v)
            seen = seen_by_training(scene, i, train, dep)
            forest = seen & textured(photo)
            centres = torch.stack([views[j].center for j in train])
            nearest = centres[(centres - v.center).norm(dim=1).argmin()]
            blur = lambda x, s: cv2.GaussianBlur(x, (0, 0), s)
            line = {
                "case": "brighton_diagnosis",
                "tag": args.tag,
                "view": scene.cameras[i].name,
                "psnr_seen": psnr_where(img, photo, seen),
                "forest_frac": round(float(forest.mean()), 3),
                "psnr_forest": psnr_where(img, photo, forest),
                "psnr_rest": psnr_where(img, photo, seen & ~forest),
                "psnr_both_blurred4": psnr_where(blur(img, 4), blur(photo, 4), seen),
                "psnr_best_shift3": best_shift_psnr(img, photo, seen),
                "psnr_render_blurred": {str(s): psnr_where(blur(img, s), photo, seen) for s in (1, 2, 3, 4, 8)},
                "psnr_photo_blurred": {str(s): psnr_where(blur(photo, s), photo, seen) for s in (2, 4, 8, 16)},
                "psnr_render_coarse_fixed": {
                    str(s): psnr_where(np.clip(img - blur(img, s) + blur(photo, s), 0, 1), photo, seen)
                    for s in (2, 4, 8, 16)
                },
                "forest_std_photo": round(float(photo[forest].std(0).mean()), 3),
                "forest_std_render": round(float(img[forest].std(0).mean()), 3),
                "psnr_nearest_direction": psnr_where(render(v, nearest)[0], photo, seen),
                "psnr_nadir_direction": psnr_where(render(v, "nadir")[0], photo, seen),
            }
            out.append(line)
            print(json.dumps(line), flush=True)
    finally:
        AnchorModel._mlp_input = original
    return out


if __name__ == "__main__":
    main()
