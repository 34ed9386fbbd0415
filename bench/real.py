"""Real photos in the loop (issue 13): the whole pipeline (plan, block actors, merge + TSDF, eval)
on the Brighton Beach drone flight, then what a user would look at.

    .venv/bin/python bench/real.py                          # repository copy (800x450), downscale 2
    .venv/bin/python bench/real.py --full                   # ../shared 1600x900 photos, downscale 4
    .venv/bin/python bench/real.py --set train.appearance_dim=0 --tag no_appearance

Both give 400x225 training images (the issue's `downscale: 4` of the 1600x900 flight). Prints one
JSON line per test view (PSNR, SSIM, the fraction of the image that renders black or flat where
the photo is textured) and one summary line (test and train PSNR, times), and writes the test
renders next to their photos, with the bad pixels in red, to bench/results/real_<tag>.png."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
DATA = ROOT / "tests" / "data" / "brighton_beach"
FULL = ROOT.parent / "shared" / "data" / "brighton_beach"


def local_std(gray: np.ndarray, k: int = 7) -> np.ndarray:
    import cv2
    m = cv2.blur(gray, (k, k))
    return np.sqrt(np.maximum(cv2.blur(gray * gray, (k, k)) - m * m, 0))


def bad_pixels(render: np.ndarray, photo: np.ndarray) -> dict:
    """Pixels (float RGB in [0,1]) that render black (luma < 0.03) or flat (7x7 std < 0.004)
    where the photo is neither (luma > 0.1, std > 0.02): what the eye reads as holes and smears."""
    w = np.array([0.299, 0.587, 0.114], np.float32)
    lr, lp = render @ w, photo @ w
    sr, sp = local_std(lr), local_std(lp)
    black = (lr < 0.03) & (lp > 0.1)
    flat = (sr < 0.004) & (sp > 0.02) & ~black
    return {"black": black, "flat": flat, "black_frac": float(black.mean()), "flat_frac": float(flat.mean()),
            "bad_frac": float((black | flat).mean())}


def write_config(path: Path, out: Path, full: bool, iterations: int, sets: list[str]) -> None:
    import yaml
    data = FULL if full else DATA
    cfg = {"scene": {"colmap": str(data / "sparse" / "0"), "images": str(data / "images"),
                     "downscale": 4 if full else 2, "test_every": 6},
           "partition": {"cells": [2, 1]}, "train": {"iterations": iterations}, "cluster": {"workers": 2},
           "output": str(out)}
    for s in sets:
        key, val = s.split("=", 1)
        sec, k = key.split(".", 1)
        cfg.setdefault(sec, {})[k] = yaml.safe_load(val)
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))


def picture(rows: list[tuple[str, np.ndarray, np.ndarray, dict]], dst: Path) -> None:
    """Photo | render | render with black (red) and flat (magenta) pixels, one row per view."""
    import cv2
    out = []
    for name, photo, render, bad in rows:
        marked = render.copy()
        marked[bad["black"]] = (0, 0, 1)
        marked[bad["flat"]] = (1, 0, 1)
        row = np.concatenate([photo, render, marked], 1)
        img = (np.clip(row, 0, 1)[:, :, ::-1] * 255 + 0.5).astype(np.uint8)
        cv2.putText(img, f"{name}  photo | render {bad['psnr']:.2f} dB | black/flat {100 * bad['bad_frac']:.1f} %",
                    (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        out.append(img)
    dst.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dst), np.concatenate(out, 0))


def train_psnr(cfg, scene, plan, run: Path) -> float:
    import torch
    from merger.merge import load_merged
    from worker.device import image_to
    from worker.losses import psnr
    from worker.train import aligned_views
    merged = load_merged(run / "merged" / "model.pt", cfg)
    test = set(scene.test_indices(cfg.scene.test_every))
    ps = []
    with torch.no_grad():
        for v in aligned_views(scene, plan.T, [i for i in range(len(scene.cameras)) if i not in test]):
            ps.append(psnr(merged.render(v).image, image_to(scene.image_u8(v.index), torch.device("cpu"))))
    return float(np.mean(ps))


def main(argv=None) -> dict:
    import cv2
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the 1600x900 photos in ../shared (downscale 4)")
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--tag", default="brighton")
    ap.add_argument("--out", default="/tmp/giga_real", help="run folders go to OUT/<tag>")
    ap.add_argument("--results", default=str(ROOT / "bench" / "results"))
    args = ap.parse_args(argv)
    if args.full and not FULL.is_dir():
        sys.exit(f"{FULL}: not found (the full-resolution flight lives in ../shared beside the checkout)")
    from core.config import load_config
    from core.scene import scene_from_config
    from planner.plan import Plan
    run = Path(args.out) / args.tag
    run.parent.mkdir(parents=True, exist_ok=True)
    cfg_path = run.parent / f"{args.tag}.yaml"
    write_config(cfg_path, run, args.full, args.iterations, args.set)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", "run", str(cfg_path), "-q"], cwd=ROOT,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"giga-orchestrate run failed ({p.returncode}):\n{(p.stdout + p.stderr)[-3000:]}")
    m = json.loads((run / "metrics.json").read_text())
    cfg = load_config(cfg_path)
    scene = scene_from_config(cfg)
    plan = Plan.model_validate_json((run / "plan" / "plan.json").read_text())
    rows, worst = [], []
    for name, vm in m["views"].items():
        photo = scene.image(scene.camera_index(name))
        render = cv2.imread(str(run / "eval" / "renders" / Path(name).with_suffix(".png")))[:, :, ::-1] / 255.0
        bad = bad_pixels(render.astype(np.float32), photo.astype(np.float32))
        bad["psnr"] = vm["psnr"]
        rows.append((name, photo, render, bad))
        line = {"case": "brighton_test_view", "tag": args.tag, "view": name, "psnr": round(vm["psnr"], 2),
                "ssim": round(vm["ssim"], 3), "black_frac": round(bad["black_frac"], 4),
                "flat_frac": round(bad["flat_frac"], 4)}
        worst.append(bad["bad_frac"])
        print(json.dumps(line), flush=True)
    png = Path(args.results) / f"real_{args.tag}.png"
    picture(rows, png)
    summary = {"case": "brighton", "tag": args.tag, "full": args.full, "iterations": args.iterations,
               "sets": args.set, "test_psnr": round(m["psnr"], 2), "test_ssim": round(m["ssim"], 3),
               "min_view_psnr": round(min(v["psnr"] for v in m["views"].values()), 2),
               "train_psnr": round(train_psnr(cfg, scene, plan, run), 2),
               "max_bad_frac": round(max(worst), 4), "train_s": m["timings"]["train_s"],
               "wall_s": round(wall, 1), "gaussians": m["gaussians"], "picture": str(png)}
    print(json.dumps(summary), flush=True)
    return summary


if __name__ == "__main__":
    main()
