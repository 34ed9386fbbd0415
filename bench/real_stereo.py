"""Would a dense multi-view stereo depth place the forest better than the model does? (issue 13)

For each test view of a finished `bench/real.py` run, its nearest training photo gets a plane-sweep
stereo depth from training photos only: per pixel, of 41 depths (0.6-1.4x the merged model's),
the one whose NCC over a window x window patch with the best two of its 4 nearest training
neighbours is highest (winner takes all; `stereo_conf`: only where that NCC passes 0.5, the
model's depth elsewhere). The held-out photo then judges each depth: the training photo's
pixels placed at it and looked up in the held-out photo, PSNR against the training photo's own
colours (all pixels the held-out view frames, and the forest: 7x7 luma deviation over 0.05).
If stereo beat the model here, supervising the model with it would be worth building.

    .venv/bin/python bench/real_stereo.py /tmp/giga_real/b1500 [--window 11]"""

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from bench.real import local_std
from bench.real_depth import view_rays, warp
from core.config import load_config
from core.scene import scene_from_config
from merger.merge import load_merged
from planner.plan import load_plan
from worker.train import neighbours, plan_views


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a run folder of bench/real.py")
    ap.add_argument("--window", type=int, default=11)
    a = ap.parse_args()
    run, win = a.run, a.window
    cfg = load_config(run / "config.yaml")
    scene, plan = scene_from_config(cfg), load_plan(run)
    merged = load_merged(run / "merged" / "model.pt", cfg)
    test = scene.held_out(cfg.scene)
    tr_idx = [i for i in range(len(scene.cameras)) if i not in set(test)]
    train = plan_views(scene, plan, tr_idx)
    nb = neighbours(train)
    gray = lambda im: (im @ np.array([0.299, 0.587, 0.114], np.float32)).astype(np.float32)

    def box(x):
        return cv2.blur(x, (win, win))

    def ncc(a, b):
        ma, mb = box(a), box(b)
        va, vb = box(a * a) - ma * ma, box(b * b) - mb * mb
        return (box(a * b) - ma * mb) / np.sqrt(np.maximum(va * vb, 1e-10))

    ratios = np.linspace(0.6, 1.4, 41)
    for tv in plan_views(scene, plan, test):
        k = min(range(len(train)), key=lambda j: float((train[j].center - tv.center).norm()))
        ref = train[k]
        with torch.no_grad():
            dm = merged.render(ref).depth[..., 0].numpy().astype(np.float64)
        dm = np.where(dm > 0, dm, np.median(dm[dm > 0]))
        rays, c = view_rays(ref)
        img_r = scene.image(ref.index)
        g_r = gray(img_r)
        others = [(train[j], gray(scene.image(train[j].index))) for j in nb[k][:4]]
        scores = np.full((len(ratios),) + dm.shape, -2, np.float32)
        for ri, r in enumerate(ratios):
            per = []
            for view_n, gray_n in others:
                g_n = warp(gray_n, view_n, rays, c, dm * r, outside=np.nan)
                ok = np.isfinite(g_n)
                s = ncc(g_r, np.where(ok, g_n, g_r.mean()))
                s[box(ok.astype(np.float32)) < 0.999] = np.nan
                per.append(s)
            per = np.stack(per)
            per = np.where(np.isnan(per), -1, per)
            top = -np.sort(-per, 0)[:2].mean(0)  # best two neighbours (occlusion)
            scores[ri] = top
        best = scores.argmax(0)
        ds = dm * ratios[best]
        conf = scores.max(0)
        # judge by the held-out photo: ref's pixels placed at each depth, seen in the test photo
        gt = scene.image(tv.index)
        out = {
            "case": "brighton_stereo",
            "run": run.name,
            "test": scene.cameras[tv.index].name,
            "ref": scene.cameras[ref.index].name,
            "window": win,
        }
        forest = local_std(g_r) > 0.05
        for name, d in (("model", dm), ("stereo", ds), ("stereo_conf", np.where(conf > 0.5, ds, dm))):
            s = warp(gt, tv, rays, c, d, outside=np.nan)
            ok = np.isfinite(s).all(-1)
            out[name] = round(float(-10 * np.log10(((s - img_r) ** 2).mean(-1)[ok].mean())), 2)
            out[name + "_forest"] = round(float(-10 * np.log10(((s - img_r) ** 2).mean(-1)[ok & forest].mean())), 2)
        out["conf_frac"] = round(float((conf > 0.5).mean()), 3)
        out["median_ratio_forest"] = round(float(np.median(ratios[best][forest])), 3)
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
