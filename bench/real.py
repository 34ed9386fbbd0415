"""Real photos in the loop: the whole pipeline (plan, block actors, merge + TSDF, eval)
on the Brighton Beach drone flight, then what a user would look at.

    .venv/bin/python -m bench.real                       # repository copy (800x450), downscale 2
    .venv/bin/python -m bench.real --full                # ../shared 1600x900 photos, downscale 4
    .venv/bin/python -m bench.real --set train.appearance_dim=0 --tag no_appearance
    .venv/bin/python -m bench.real --set 'scene.test_images=[DJI_0021.JPG, DJI_0027.JPG]' --tag mid
                                                         # other held-out views (default: test_every 6)

Both give 400x225 training images (`downscale: 4` of the 1600x900 flight). Prints one
JSON line per test view (PSNR, SSIM, the fraction of the image that renders black or flat where
the photo is textured, and the share and PSNR of the pixels seen by 0, 1, 2, 3 or 4+ training
photos) and one summary line (test and train PSNR, times), and writes the test
renders next to their photos, with the bad pixels in red, to bench/results/real_<tag>.png."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from merger.photo_metrics import (
    COUNT_RGB,
    VIEW_BINS,
    bad_pixels,
    by_views,
    exposure_matched,
    pooled_by_views,
    psnr_np,
    rounded,
    textured,
    views_seeing,
)

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data" / "brighton_beach"
FULL = ROOT.parent / "shared" / "data" / "brighton_beach"


def write_config(path: Path, out: Path, full: bool, iterations: int, sets: list[str], downscale: int = 1) -> None:
    import yaml

    data = FULL if full else DATA
    cfg = {
        "scene": {
            "colmap": str(data / "sparse" / "0"),
            "images": str(data / "images"),
            "downscale": (4 if full else 2) * downscale,
            "test_every": 6,
            "background": "ground",
        },  # as configs/brighton_beach.yaml
        "partition": {"cells": [2, 1]},
        "train": {"iterations": iterations},
        "cluster": {"workers": 2},
        "output": str(out),
    }
    for s in sets:
        key, val = s.split("=", 1)
        *secs, k = key.split(".")  # "seed=1" or "train.lambda_local=0"
        d = cfg
        for sec in secs:
            d = d.setdefault(sec, {})
        d[k] = yaml.safe_load(val)
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))


def picture(rows: list[tuple[str, np.ndarray, np.ndarray, dict]], dst: Path) -> None:
    """Photo | render | render with black (red) and flat (magenta) pixels and what no training
    photo sees tinted cyan | (with `bad["count"]`) the photo tinted by how many training photos
    see each pixel, one row per view."""
    import cv2

    out = []
    for name, photo, render, bad in rows:
        marked = render.copy()
        marked[bad["black"]] = (0, 0, 1)
        marked[bad["flat"]] = (1, 0, 1)
        if "seen" in bad:  # what no training photo sees: tinted cyan
            marked[~bad["seen"]] = 0.5 * marked[~bad["seen"]] + 0.5 * np.array([0, 1, 1])
        panels = [photo, render, marked]
        if "count" in bad:
            gray = (photo @ np.array([0.299, 0.587, 0.114]))[..., None]
            panels.append(0.4 * gray + 0.6 * COUNT_RGB[np.minimum(bad["count"], 4)])
        row = np.concatenate(panels, 1)
        img = (np.clip(row, 0, 1)[:, :, ::-1] * 255 + 0.5).astype(np.uint8)
        cv2.putText(
            img,
            f"{name}  photo | render {bad['psnr']:.2f} dB | black/flat {100 * bad['bad_frac']:.1f} %",
            (6, 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        if "count" in bad:
            x = 3 * photo.shape[1] + 6
            cv2.putText(
                img,
                "training photos that see it:",
                (x, 18),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
            for k, label in enumerate(VIEW_BINS):
                c = tuple(int(255 * v) for v in COUNT_RGB[k][::-1])
                # outlined (shifted black copies: readable on any tint), then the bin's colour
                for dx, dy, colour in (
                    (-1, 0, (0, 0, 0)),
                    (1, 0, (0, 0, 0)),
                    (0, -1, (0, 0, 0)),
                    (0, 1, (0, 0, 0)),
                    (0, 0, c),
                ):
                    cv2.putText(
                        img, label, (x + 36 * k + dx, 38 + dy), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 2, cv2.LINE_AA
                    )
        out.append(img)
    dst.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dst), np.concatenate(out, 0))


def render_all(cfg, scene, plan, run: Path, indices):
    """{index: (image [H,W,3] float, depth [H,W] with 0 where alpha < 0.5)} of the merged model."""
    import torch

    from merger.merge import load_merged
    from worker.views import plan_views

    merged = load_merged(run / "merged" / "model.pt", cfg)
    out = {}
    with torch.no_grad():
        for v in plan_views(scene, plan, indices):
            o = merged.render(v)
            dep = o.depth[..., 0].numpy().copy()
            dep[o.alpha[..., 0].numpy() < 0.5] = 0
            out[v.index] = (o.image.clamp(0, 1).numpy(), dep)
    return out


def appearance_gains(cfg, scene, plan, run: Path) -> dict | None:
    """Does the appearance model absorb each photo's exposure and white balance? Per block and
    training photo: the photo's mean colour over the clean render's (the gain the photo shows,
    per channel) against the mean multiplier the appearance net applies for that photo. Returns
    the correlation of their logs over all photos and channels (1 = it absorbs them), and the
    spread of the photos' own gains (how much there is to absorb)."""
    import torch

    from worker.appearance import Appearance
    from worker.views import level_fn, load_block_model, plan_views, render_view

    if not cfg.train.appearance_dim:
        return None
    names = scene._name_to_idx()
    test = set(scene.held_out(cfg.scene))
    shown, learned = [], []
    for b in plan.blocks:
        d = run / "blocks" / str(b.id)
        model, ck = load_block_model(d, cfg)
        idx = [names[n] for n in b.cameras]
        train = [i for i in idx if i not in test] or idx
        app = Appearance(len(train), cfg.train.appearance_dim)
        app.load_state(ck["appearance"])
        with torch.no_grad():
            for slot, v in enumerate(plan_views(scene, plan, train)):
                _, o = render_view(model, v, level_fn(plan.lv()))
                img = o.image.clamp(1e-3, 1)
                photo = torch.from_numpy(scene.image(v.index))
                ok = o.alpha[..., 0] > 0.9
                if ok.sum() < 100:
                    continue
                shown.append((photo[ok].mean(0) / img[ok].mean(0)).log().numpy())
                learned.append((app(img, slot)[ok].mean(0) / img[ok].mean(0)).log().numpy())
    if not shown:
        return None
    a, b = np.concatenate(shown), np.concatenate(learned)
    # the photos' mean gain over the clean render, per channel: 1 = renders without appearance
    # (test views, the PLY) show the photos' average exposure
    bias = np.exp(np.stack(shown).mean(0))
    return {
        "gain_log_corr": round(float(np.corrcoef(a, b)[0, 1]), 3),
        "photo_gain_spread": round(float(np.exp(a.std())), 3),
        "photos": len(shown),
        "photo_over_render": [round(float(x), 3) for x in bias],
    }


def main(argv=None) -> dict:

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the 1600x900 photos in ../shared (downscale 4)")
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--smaller", type=int, default=1, help="train at 1/k of the 400x225 size (tests)")
    ap.add_argument("--tag", default="brighton")
    ap.add_argument("--out", default="/tmp/giga_real", help="run folders go to OUT/<tag>")
    ap.add_argument("--results", default=str(ROOT / "bench" / "results"))
    ap.add_argument(
        "--score-only",
        action="store_true",
        help="score an existing run folder without training (no Ray cluster): merge again if the "
        "merge settings changed (scene.background, merge.*), evaluate, score",
    )
    args = ap.parse_args(argv)
    if args.full and not FULL.is_dir():
        sys.exit(f"{FULL}: not found (the full-resolution flight lives in ../shared beside the checkout)")
    from core.config import load_config
    from core.scene import scene_from_config
    from planner.plan import Plan

    run = Path(args.out) / args.tag
    run.parent.mkdir(parents=True, exist_ok=True)
    cfg_path = run.parent / f"{args.tag}.yaml"
    write_config(cfg_path, run, args.full, args.iterations, args.set, args.smaller)
    t0 = time.perf_counter()
    if not args.score_only:
        p = subprocess.run(
            [sys.executable, "-m", "orchestrator.cli", "run", str(cfg_path), "-q"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        if p.returncode != 0:
            sys.exit(f"giga-orchestrate run failed ({p.returncode}):\n{(p.stdout + p.stderr)[-3000:]}")
    cfg = load_config(cfg_path)
    scene = scene_from_config(cfg)
    plan = Plan.model_validate_json((run / "plan" / "plan.json").read_text())
    if args.score_only:
        from orchestrator.stages import stage_eval, stage_merge

        stage_merge(cfg, scene, plan, run, quiet=True)  # skipped when up to date
        stage_eval(cfg, scene, plan, run, quiet=True)
    wall = time.perf_counter() - t0
    m = json.loads((run / "metrics.json").read_text())
    test = scene.held_out(cfg.scene)
    train = [i for i in range(len(scene.cameras)) if i not in set(test)]
    renders = render_all(cfg, scene, plan, run, range(len(scene.cameras)))
    rows, lines, bins, bins_tex = [], [], [], {}
    for i in test:
        name = scene.cameras[i].name
        photo, (render, depth) = scene.image(i), renders[i]
        bad = bad_pixels(render.astype(np.float32), photo)
        count = views_seeing(scene, i, train, depth)
        seen = count > 0
        bad["seen"], bad["count"] = seen, count
        bad["psnr"] = m["views"][name]["psnr"]
        rows.append((name, photo, render, bad))
        line = {
            "case": "brighton_test_view",
            "tag": args.tag,
            "view": name,
            "psnr": round(bad["psnr"], 2),
            "ssim": round(m["views"][name]["ssim"], 3),
            "psnr_seen": round(psnr_np(render, photo, seen), 2) if seen.any() else None,
            "psnr_unseen": round(psnr_np(render, photo, ~seen), 2) if (~seen).any() else None,
            "unseen_frac": round(float((~seen).mean()), 4),
            "black_frac": round(bad["black_frac"], 4),
            "flat_frac": round(bad["flat_frac"], 4),
            "bad_frac_seen": round(float(((bad["black"] | bad["flat"]) & seen).sum() / max(seen.sum(), 1)), 4),
            "exposure": exposure_matched(render.astype(np.float32), photo),
        }
        bins.append(by_views(render, photo, count))
        line["by_views"] = rounded(bins[-1])
        # the same bins over the textured pixels (the forest) and the rest: how many photos see a
        # pixel and what it shows are not independent (the forest is where few photos see)
        tex = textured(photo)
        for part, sel in (("textured", tex), ("smooth", ~tex)):
            split = by_views(render, photo, np.where(sel, count, -1))
            bins_tex.setdefault(part, []).append(split)
            line[f"by_views_{part}"] = rounded(split)
        lines.append(line)
        print(json.dumps(line), flush=True)
    png = Path(args.results) / f"real_{args.tag}.png"
    picture(rows, png)
    tr = [psnr_np(renders[i][0], scene.image(i), np.ones(renders[i][1].shape, bool)) for i in train]
    seen_mse = [10 ** (-x["psnr_seen"] / 10) for x in lines if x["psnr_seen"] is not None]
    summary = {
        "case": "brighton",
        "tag": args.tag,
        "full": args.full,
        "iterations": args.iterations,
        "sets": args.set,
        "test_psnr": round(m["psnr"], 2),
        "test_ssim": round(m["ssim"], 3),
        "min_view_psnr": round(min(x["psnr"] for x in lines), 2),
        "test_psnr_seen": round(float(np.mean([10 * np.log10(1 / e) for e in seen_mse])), 2),
        "test_psnr_seen_pooled": round(float(-10 * np.log10(np.mean(seen_mse))), 2),
        "test_by_views": pooled_by_views(bins),
        **{f"test_by_views_{part}": pooled_by_views(b) for part, b in bins_tex.items()},
        "train_psnr": round(float(np.mean(tr)), 2),
        "max_bad_frac": round(max(x["black_frac"] + x["flat_frac"] for x in lines), 4),
        "max_bad_frac_seen": round(max(x["bad_frac_seen"] for x in lines), 4),
        "train_s": {k: round(v, 1) for k, v in m["timings"]["train_s"].items()},
        "wall_s": round(wall, 1),
        "gaussians": m["gaussians"],
        "anchors": {
            r.parent.name: json.loads(r.read_text()).get("anchors")
            for r in sorted(Path(run).glob("blocks/*/result.json"))
        },
        "picture": str(png),
        "appearance": appearance_gains(cfg, scene, plan, run),
    }
    print(json.dumps(summary), flush=True)
    return summary


if __name__ == "__main__":
    main()
