"""Is the model's surface at the right depth where a held-out photo sees it? (issue 13)

For each test view of a finished `bench/real.py` run: its nearest training photo is warped into
it through the model's rendered depth, and through an oracle depth — per 31x31 window, the
depth in 0.6-1.4x the model's at which the warp matches the test photo best. If the model's
depth were right, the oracle would gain little (on grass and road it gains about 0.6 dB, what
picking among 41 depths buys anywhere); a large gain and a median correction far from 1 say the
surface sits at the wrong height. Beside it, on the same pixels: the render itself; the mean of
the 4 nearest training photos warped through the model's depth (image-based rendering: do the
geometry or the colours lose the view?); and a ceiling for anything that draws each pixel from
one photo, per window the best of every training photo at every ratio, chosen against the test
photo (a cheat twice over). Prints one JSON line per view.

    .venv/bin/python bench/real_depth.py /tmp/giga_real/brighton"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def psnr(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    return float(-10 * np.log10(((a - b) ** 2).mean(-1)[m].mean()))


def view_rays(v) -> tuple[np.ndarray, np.ndarray]:
    """World directions [H,W,3] (camera z = 1) through the pixel centres of `v`, and its centre."""
    vv, uu = np.mgrid[0 : v.height, 0 : v.width]
    Rt = v.viewmat.numpy()
    rays_w = (np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu)], -1) @ np.linalg.inv(v.K.numpy()).T) @ Rt[:3, :3]
    return rays_w, -Rt[:3, :3].T @ Rt[:3, 3]


def warp(
    src: np.ndarray, src_view, rays_w: np.ndarray, centre: np.ndarray, depth: np.ndarray, outside: float = -1.0
) -> np.ndarray:
    """`src` [H,W,3] (or [H,W]) seen at the points centre + depth * rays_w of another view
    (`outside` where a sample reaches past its frame)."""
    import cv2

    M, K = src_view.viewmat.numpy(), src_view.K.numpy()
    p = (centre + rays_w * depth[..., None]) @ M[:3, :3].T + M[:3, 3]
    p = p @ K.T
    u = (p[..., 0] / p[..., 2] - 0.5).astype(np.float32)
    v = (p[..., 1] / p[..., 2] - 0.5).astype(np.float32)
    return cv2.remap(src, u, v, cv2.INTER_LINEAR, borderValue=(outside, outside, outside))


def run_args(ap) -> None:
    """The arguments naming a finished run: its folder, and where to read its flight from."""
    ap.add_argument("run", type=Path, help="a run folder of bench/real.py (or giga-orchestrate run)")
    ap.add_argument(
        "--data",
        type=Path,
        help="read the flight from DATA/sparse/0 and DATA/images instead "
        "of where the run's config says (a run made in another checkout)",
    )


def load_run(a):
    """(scene, plan, merged model, held-out views, training views) of the run `a` names (`run_args`)."""
    from core.config import load_config
    from core.scene import scene_from_config
    from merger.merge import load_merged
    from planner.plan import load_plan
    from worker.train import plan_views

    cfg = load_config(a.run / "config.yaml")
    if a.data:
        cfg.scene.colmap, cfg.scene.images = a.data / "sparse" / "0", a.data / "images"
    scene, plan = scene_from_config(cfg), load_plan(a.run)
    merged = load_merged(a.run / "merged" / "model.pt", cfg)
    test = scene.held_out(cfg.scene)
    train = plan_views(scene, plan, [i for i in range(len(scene.cameras)) if i not in set(test)])
    return scene, plan, merged, plan_views(scene, plan, test), train


def main(argv=None):
    import cv2
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    run_args(ap)
    ap.add_argument("--window", type=int, default=31)
    a = ap.parse_args(argv)
    scene, plan, merged, tests, train = load_run(a)
    ratios = np.linspace(0.6, 1.4, 41)
    for v in tests:
        with torch.no_grad():
            depth = merged.render(v).depth[..., 0].numpy()
        depth = np.where(depth > 0, depth, np.median(depth[depth > 0]))
        H, W = depth.shape
        gt = scene.image(v.index)
        rays_w, centre = view_rays(v)
        src_v = min(train, key=lambda t: float((t.center - v.center).norm()))
        src = scene.image(src_v.index)
        err = np.full((H, W), np.inf, np.float32)
        best, pick, inside = np.zeros_like(gt), np.ones((H, W)), np.ones((H, W), bool)
        for r in ratios:
            w = warp(src, src_v, rays_w, centre, depth * r)
            ok = w[..., 0] >= 0
            inside &= ok
            e = cv2.blur(((w - gt) ** 2).mean(-1), (a.window, a.window))
            e[~ok] = np.inf
            up = e < err
            err[up], best[up], pick[up] = e[up], w[up], r
        model = warp(src, src_v, rays_w, centre, depth)
        with torch.no_grad():
            render = merged.render(v).image.clamp(0, 1).numpy()
        # image-based rendering through the model's depth: the mean of the 4 nearest training
        # photos that frame each pixel's surface point; against the render on the same pixels it
        # tells whether the geometry or the colours lose the held-out view
        near = sorted(train, key=lambda t: float((t.center - v.center).norm()))[:4]
        acc, cnt = np.zeros_like(gt), np.zeros((H, W), np.float32)
        for t in near:
            w = warp(scene.image(t.index), t, rays_w, centre, depth)
            ok = w[..., 0] >= 0
            acc[ok] += w[ok]
            cnt += ok
        covered = cnt > 0
        ibr = acc / np.maximum(cnt, 1)[..., None]
        # each of the 6 nearest training photos alone, warped through the model's depth, against
        # the render on the pixels it frames
        per = []
        for t in sorted(train, key=lambda t: float((t.center - v.center).norm()))[:6]:
            w = warp(scene.image(t.index), t, rays_w, centre, depth)
            ok = w[..., 0] >= 0
            if ok.mean() >= 0.05:
                per.append(
                    {
                        "from": scene.cameras[t.index].name,
                        "distance": round(float((t.center - v.center).norm()), 2),
                        "overlap": round(float(ok.mean()), 3),
                        "warp_psnr": round(psnr(w, gt, ok), 2),
                        "render_psnr": round(psnr(render, gt, ok), 2),
                    }
                )
        # a ceiling for anything that draws a pixel from one photo: per window, the best of every
        # training photo at every depth ratio, chosen against the test photo itself (a cheat twice)
        err_any = np.full((H, W), np.inf, np.float32)
        best_any = np.zeros_like(gt)
        err_gain = np.full((H, W), np.inf, np.float32)  # ... and with a gain per window and channel
        box = lambda x: cv2.blur(x, (a.window, a.window))
        gt2 = box(gt * gt)
        for t in train:
            img = scene.image(t.index)
            for r in ratios:
                w = warp(img, t, rays_w, centre, depth * r)
                ok = w[..., 0] >= 0
                e = cv2.blur(((w - gt) ** 2).mean(-1), (a.window, a.window))
                e[cv2.erode(ok.astype(np.uint8), np.ones((a.window, a.window), np.uint8)) == 0] = np.inf
                up = e < err_any
                err_any[up], best_any[up] = e[up], w[up]
                wc = np.maximum(w, 0)
                eg = (gt2 - box(wc * gt) ** 2 / np.maximum(box(wc * wc), 1e-6)).mean(-1)
                eg[np.isinf(e)] = np.inf
                err_gain = np.minimum(err_gain, eg)
        any_ok = np.isfinite(err_any)
        halves = {"left": np.s_[:, : W // 2], "right": np.s_[:, W // 2 :]}
        print(
            json.dumps(
                {
                    "case": "brighton_depth",
                    "run": str(a.run),
                    "view": scene.cameras[v.index].name,
                    "from": scene.cameras[src_v.index].name,
                    "overlap": round(float(inside.mean()), 3),
                    "warp_psnr_model_depth": round(psnr(model, gt, inside), 2),
                    "warp_psnr_oracle_depth": round(psnr(best, gt, inside), 2),
                    "render_psnr_same_pixels": round(psnr(render, gt, inside), 2),
                    "ibr4_covered": round(float(covered.mean()), 3),
                    "ibr4_psnr_model_depth": round(psnr(ibr, gt, covered), 2),
                    "render_psnr_ibr4_pixels": round(psnr(render, gt, covered), 2),
                    "oracle_any_covered": round(float(any_ok.mean()), 3),
                    "oracle_any_psnr": round(psnr(best_any, gt, any_ok), 2),
                    "render_psnr_oracle_any_pixels": round(psnr(render, gt, any_ok), 2),
                    "neighbours": per,
                    "oracle_any_gain_psnr": round(float(-10 * np.log10(np.maximum(err_gain[any_ok], 0).mean())), 2),
                    **{
                        f"oracle_ratio_median_{k}": round(float(np.median(pick[s][inside[s]])), 3)
                        for k, s in halves.items()
                    },
                    **{f"depth_median_{k}": round(float(np.median(depth[s])), 3) for k, s in halves.items()},
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
