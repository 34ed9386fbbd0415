"""Training speed on one device, one JSON line per case (bench/gpu_check.sh runs it on CUDA).

    python -m bench.gpu_train demo --device cuda --iterations 2000     # a demo block (bench/gpu_bundle.py pack)
    python -m bench.gpu_train synthetic --device cuda --width 1152 --height 864 --gaussians 1000000

`demo` trains block 0 of the packed demo plan from scratch and prints iterations/s, peak GPU
memory and its test PSNR. `synthetic` times full training iterations (every loss on, the
multi-view losses every second iteration as in training, densification off so the count stays)
on a textured plane seen by three nadir cameras, with about `--gaussians` decoded Gaussians: the
paper's 4x-downscaled 4K aerial views. Imports nothing beyond torch, numpy, OpenCV, pydantic,
PyYAML (and gsplat on CUDA)."""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def _peak_mb(dev):
    return round(torch.cuda.max_memory_allocated() / 2**20, 1) if dev.type == "cuda" else None


def demo(args):
    from bench.gpu_bundle import load_bundle
    from worker.train import train_block

    cfg, scene = load_bundle(Path(args.bundle))
    cfg.train.iterations = args.iterations
    cfg.train.checkpoint_every = 10**9
    dev = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(tempfile.mkdtemp(prefix="giga-gpu-"))
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    r = train_block(cfg.output / "plan", args.block, scene, cfg, out, device=dev)
    _sync(dev)
    dt = time.perf_counter() - t0
    shutil.rmtree(out, ignore_errors=True)
    print(
        json.dumps(
            {
                "bench": "demo_block",
                "device": r["device"],
                "block": args.block,
                "iterations": args.iterations,
                "seconds": round(dt, 1),
                "it_per_s": round(args.iterations / dt, 2),
                "peak_gpu_mb": _peak_mb(dev),
                "test_psnr": r["test_psnr"],
                "anchors": r["anchors"],
                "gaussians": r["gaussians"],
                "threads": torch.get_num_threads(),
            }
        ),
        flush=True,
    )


def synthetic_scene(folder: Path, W: int, H: int, n_anchors: int):
    """A textured plane (random blobs) under three nadir cameras; one SfM point per anchor."""
    import cv2

    from core.scene import Camera, ImageCache, Scene

    side = int(np.ceil(np.sqrt(n_anchors)))
    spacing = 0.1
    L = side * spacing
    g = np.random.default_rng(0)
    xs = (np.arange(side) + 0.5) * spacing - L / 2
    X, Y = np.meshgrid(xs, xs)
    pts = np.stack([X.ravel(), Y.ravel(), 0.02 * g.standard_normal(side * side)], -1)[:n_anchors]
    h = 40.0
    f = 0.5 * W * h / (0.5 * L) * 0.95
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    R = np.diag([1.0, -1.0, -1.0])  # looking down (-z), image y along -y
    cams = []
    folder.mkdir(parents=True, exist_ok=True)
    tex = cv2.GaussianBlur(g.integers(0, 255, (H, W, 3), dtype=np.uint8), (0, 0), 3)
    for i, dx in enumerate((-2.0, 0.0, 2.0)):
        c = np.array([dx, 0.0, h])
        t = -R @ c
        p = folder / f"v{i}.png"
        cv2.imwrite(str(p), np.roll(tex, int(dx * f / h), axis=1))
        cams.append(Camera(p.name, K, R, t, W, H, p))
    n = len(pts)
    offs = np.arange(0, 3 * n + 1, 3)
    tc = np.tile(np.arange(3), n)
    txy = np.zeros((3 * n, 2))
    for i, c in enumerate(cams):
        uv, _ = c.project(pts)
        txy[i::3] = uv
    s = Scene(cams, pts, np.full((n, 3), 128, np.uint8), offs, tc, txy, ["PINHOLE"] * 3, ImageCache(512))
    s._num_images = 3
    return s, spacing


def synthetic(args):
    from core.config import Config
    from orchestrator.stages import stage_plan
    from worker.train import BlockTrainer

    dev = torch.device(args.device)
    tmp = Path(tempfile.mkdtemp(prefix="giga-syn-"))
    try:
        n_anchors = int(args.gaussians / (0.5 * 10))  # about half of the 10 offsets decode
        scene, spacing = synthetic_scene(tmp / "images", args.width, args.height, n_anchors)
        cfg = Config.model_validate(
            {
                "scene": {"colmap": str(tmp), "images": str(tmp / "images"), "test_every": 0},
                "partition": {"cells": [1, 1], "levels": 1, "v0": spacing},
                "train": {
                    "iterations": args.iterations,
                    "densify_from": 0.0,
                    "densify_until": 0.0,
                    "local_from": 0.0,
                    "multiview_from": 0.0,
                    "flatten_from": 0.0,
                },
                "output": str(tmp / "run"),
            }
        )
        stage_plan(cfg, scene, cfg.output, quiet=True)
        t = BlockTrainer(cfg.output / "plan", 0, scene, cfg, tmp / "blk", device=dev)
        warm = min(5, args.iterations // 2)
        for it in range(warm):
            t.step(it)
        _sync(dev)
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        mv = 0
        for it in range(warm, args.iterations):
            mv += "ncc" in t.step(it)
        _sync(dev)
        dt = time.perf_counter() - t0
        n = args.iterations - warm
        print(
            json.dumps(
                {
                    "bench": "synthetic_iteration",
                    "device": str(dev),
                    "width": args.width,
                    "height": args.height,
                    "gaussians": int(t._last[2]),
                    "anchors": t.model.num_anchors,
                    "iterations": n,
                    "it_per_s": round(n / dt, 2),
                    "ms_per_it": round(dt / n * 1e3, 1),
                    "multiview_iterations": mv,
                    "peak_gpu_mb": _peak_mb(dev),
                    "hours_for_120k": round(120000 / (n / dt) / 3600, 2),
                }
            ),
            flush=True,
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def roundtrip(args):
    """Save on one device, resume on the other (CPU <-> CUDA) through the checkpoint."""
    from bench.gpu_bundle import load_bundle
    from worker.checkpoint import load
    from worker.train import train_block

    cfg, scene = load_bundle(Path(args.bundle))
    cfg.train.iterations, cfg.train.checkpoint_every = 30, 15
    plan = cfg.output / "plan"
    root = Path(tempfile.mkdtemp(prefix="giga-rt-"))
    ref = {}
    for d in ("cpu", "cuda"):
        train_block(plan, 0, scene, cfg, root / f"ref-{d}", device=torch.device(d))
        ref[d] = load(root / f"ref-{d}" / "ckpt.pt")["model"]
    for a, b in (("cuda", "cpu"), ("cpu", "cuda")):
        out = root / f"{a}-{b}"
        train_block(plan, 0, scene, cfg, out, stop_at=15, device=torch.device(a))
        r = train_block(plan, 0, scene, cfg, out, device=torch.device(b))
        m = load(out / "ckpt.pt")["model"]
        same_shape = all(m[k].shape == ref[b][k].shape for k in m)
        diff = max(float((m[k].float() - ref[b][k].float()).abs().max()) for k in m) if same_shape else None
        print(
            json.dumps(
                {
                    "bench": "checkpoint_roundtrip",
                    "saved_on": a,
                    "resumed_on": b,
                    "resumed_from": r["resumed_from"],
                    "device": r["device"],
                    "test_psnr": r["test_psnr"],
                    "finite": all(bool(torch.isfinite(v.float()).all()) for v in m.values()),
                    "same_shapes_as_uninterrupted": same_shape,
                    "max_abs_diff": diff,
                }
            ),
            flush=True,
        )
    shutil.rmtree(root, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="case", required=True)
    d = sub.add_parser("demo")
    d.add_argument("--bundle", default=str(ROOT / "bench" / "gpu_bundle"))
    d.add_argument("--block", type=int, default=0)
    d.add_argument("--iterations", type=int, default=2000)
    d.add_argument("--device", default="cuda")
    d.add_argument("--threads", type=int, default=0)
    s = sub.add_parser("synthetic")
    s.add_argument("--width", type=int, default=1152)
    s.add_argument("--height", type=int, default=864)
    s.add_argument("--gaussians", type=int, default=1_000_000)
    s.add_argument("--iterations", type=int, default=60)
    s.add_argument("--device", default="cuda")
    r = sub.add_parser("roundtrip")
    r.add_argument("--bundle", default=str(ROOT / "bench" / "gpu_bundle"))
    a = ap.parse_args()
    {"demo": demo, "synthetic": synthetic, "roundtrip": roundtrip}[a.case](a)


if __name__ == "__main__":
    main()
