"""Do the photos' brightness differences follow their recorded exposures? (issue 13, `core.exposure`)

For every pair of training photos of a finished `bench/real.py` run that share at least 30 % of
the view, the second is warped into the first through the merged model's depth; the log ratio of
their mean colours over the shared pixels is regressed on the log ratio of their EXIF exposures
(through the origin). A slope of 1 per channel says one factor per photo explains the
differences; the same regression per brightness bin (luma of 9x9-pixel means, the two photos'
geometric mean) shows the camera's tone curve (1 everywhere would be a straight line). Prints one
JSON line per channel and per bin. With `--moves`, also how well each way of moving a value to
another exposure (`bench/real_response.py`'s: ignored, one factor, the run's plan's response,
the warp bins' curve) predicts the first photo's 9x9-pixel means from the warped second's: one
line per way, the PSNR pooled over all pairs' shared pixels (every pixel, not only SfM points).

    .venv/bin/python bench/real_exposure.py /tmp/giga_real/ex3000 [--moves]"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

BINS = (0.0, 0.1, 0.2, 0.3, 0.45, 0.6, 1.01)


def fit(x: np.ndarray, y: np.ndarray) -> dict:
    return {
        "pairs": int(len(x)),
        "slope": round(float(x @ y / (x @ x)), 3),
        "corr": round(float(np.corrcoef(x, y)[0, 1]), 3),
        "spread": round(float(y.std()), 3),
        "left": round(float((y - x * (x @ y / (x @ x))).std()), 3),
    }


def main(argv=None):
    import cv2
    import torch
    from real_depth import view_rays, warp

    from core.config import load_config
    from core.exposure import relative_exposures
    from core.scene import scene_from_config
    from merger.merge import load_merged
    from planner.plan import load_plan
    from worker.train import plan_views

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a run folder of bench/real.py")
    ap.add_argument("--overlap", type=float, default=0.3)
    ap.add_argument("--moves", action="store_true", help="score the ways of moving values between exposures")
    a = ap.parse_args(argv)
    cfg = load_config(a.run / "config.yaml")
    scene, plan = scene_from_config(cfg), load_plan(a.run)
    merged = load_merged(a.run / "merged" / "model.pt", cfg)
    exposure = relative_exposures([c.image_path for c in scene.cameras])  # whatever the run's setting
    if np.all(exposure == 1):
        sys.exit(f"{cfg.scene.images}: the photos record no EXIF exposure")
    test = set(scene.held_out(cfg.scene))
    views = plan_views(scene, plan, [i for i in range(len(scene.cameras)) if i not in test])
    xs, ys, binned = [], [], {k: ([], []) for k in range(len(BINS) - 1)}
    moves = {}
    if a.moves:
        from real_response import through, warp_curve

        r = plan.tone() or __import__("core.exposure", fromlist=["response_from_tracks"]).response_from_tracks(
            scene, sorted(test)
        )
        moves = {
            "ignore": lambda c, gi, gt: c,
            "linear": lambda c, gi, gt: c * gt / gi,
            "exif (tracks' response)": through(r),
            "warp bins' curve": through(warp_curve()),
        }
    sq = {k: 0.0 for k in moves}
    count = 0
    for v in views:
        with torch.no_grad():
            depth = merged.render(v).depth[..., 0].numpy()
        gt = scene.image(v.index)
        rays_w, centre = view_rays(v)
        for t in views:
            if t.index == v.index:
                continue
            w = warp(scene.image(t.index), t, rays_w, centre, depth)
            ok = (w[..., 0] >= 0) & (depth > 0)
            if ok.mean() < a.overlap:
                continue
            lx = float(np.log(exposure[v.index] / exposure[t.index]))
            xs.append(lx)
            ys.append(np.log(gt[ok].mean(0) / w[ok].mean(0)))
            if moves:
                inner = cv2.erode(ok.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0  # no blur past the frame
                gb, wb = cv2.blur(gt, (9, 9))[inner], np.clip(cv2.blur(w, (9, 9))[inner], 0.02, 1.0)
                for k, move in moves.items():
                    sq[k] += float(((move(wb, exposure[t.index], exposure[v.index]) - gb) ** 2).sum())
                count += int(inner.sum()) * 3
            la, lb = cv2.blur(gt.mean(-1), (9, 9)), cv2.blur(w.mean(-1), (9, 9))
            mid = np.sqrt(np.clip(la * lb, 1e-6, None))
            for k in binned:
                sel = ok & (mid >= BINS[k]) & (mid < BINS[k + 1]) & (lb > 0)
                if sel.sum() >= 500:
                    binned[k][0].append(lx)
                    binned[k][1].append(float(np.log(la[sel].mean() / lb[sel].mean())))
    xs, ys = np.array(xs), np.array(ys)
    for c, name in enumerate("RGB"):
        print(json.dumps({"case": "brighton_exposure", "run": a.run.name, "channel": name, **fit(xs, ys[:, c])}))
    for k, e in sq.items():
        print(
            json.dumps(
                {
                    "case": "brighton_exposure_moves",
                    "run": a.run.name,
                    "move": k,
                    "pairs": int(len(xs)),
                    "psnr": round(float(-10 * np.log10(e / max(count, 1))), 3),
                }
            )
        )
    for k, (x, y) in binned.items():
        if len(x) >= 10:
            print(
                json.dumps(
                    {
                        "case": "brighton_exposure",
                        "run": a.run.name,
                        "luma": [BINS[k], min(BINS[k + 1], 1.0)],
                        **fit(np.array(x), np.array(y)),
                    }
                )
            )


if __name__ == "__main__":
    main()
