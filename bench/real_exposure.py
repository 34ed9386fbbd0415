"""Do the photos' brightness differences follow their recorded exposures? (issue 13, `core.exposure`)

For every pair of training photos of a finished `bench/real.py` run that share at least 30 % of
the view, the second is warped into the first through the merged model's depth; the log ratio of
their mean colours over the shared pixels is regressed on the log ratio of their EXIF exposures
(through the origin). A slope of 1 per channel says one factor per photo explains the
differences; the same regression per brightness bin (luma of 9x9-pixel means, the two photos'
geometric mean) shows the camera's tone curve (1 everywhere would be a straight line). Prints one
JSON line per channel and per bin.

    .venv/bin/python bench/real_exposure.py /tmp/giga_real/ex3000"""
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
    return {"pairs": int(len(x)), "slope": round(float(x @ y / (x @ x)), 3),
            "corr": round(float(np.corrcoef(x, y)[0, 1]), 3),
            "spread": round(float(y.std()), 3), "left": round(float((y - x * (x @ y / (x @ x))).std()), 3)}


def main(argv=None):
    import cv2
    import torch
    from core.config import load_config
    from core.exposure import relative_exposures
    from core.scene import scene_from_config
    from merger.merge import load_merged
    from planner.plan import load_plan
    from real_depth import view_rays, warp
    from worker.train import plan_views
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a run folder of bench/real.py")
    ap.add_argument("--overlap", type=float, default=0.3)
    a = ap.parse_args(argv)
    cfg = load_config(a.run / "config.yaml")
    scene, plan = scene_from_config(cfg), load_plan(a.run)
    merged = load_merged(a.run / "merged" / "model.pt", cfg)
    exposure = relative_exposures([c.image_path for c in scene.cameras])     # whatever the run's setting
    if np.all(exposure == 1):
        sys.exit(f"{cfg.scene.images}: the photos record no EXIF exposure")
    test = set(scene.test_indices(cfg.scene.test_every))
    views = plan_views(scene, plan, [i for i in range(len(scene.cameras)) if i not in test])
    xs, ys, binned = [], [], {k: ([], []) for k in range(len(BINS) - 1)}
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
    for k, (x, y) in binned.items():
        if len(x) >= 10:
            print(json.dumps({"case": "brighton_exposure", "run": a.run.name,
                              "luma": [BINS[k], min(BINS[k + 1], 1.0)], **fit(np.array(x), np.array(y))}))


if __name__ == "__main__":
    main()
