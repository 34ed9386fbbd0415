"""Mesh accuracy in ground sampling distances, on the demo and on a second synthetic scene the
defaults were not tuned on (`core.demo_scene.CITY`: taller buildings, narrower streets, a
sloping ground, 640x480 photos), each run end to end through the CLI (2x2 blocks unless told).

    .venv/bin/python -m bench.geometry                         # both scenes, 1,500 iterations a block
    .venv/bin/python -m bench.geometry --scenes demo --iterations 500 --out /tmp/geo
    .venv/bin/python -m bench.geometry --scenes city --cells 2 1     # the city in two blocks

One JSON line per scene: the merged mesh's precision / recall / F-score against the ground
truth at 0.25, 0.5 and 1 nadir GSD (cropped to the ground truth's extent, over what a camera
sees), walls and roofs + ground apart, median accuracy and completeness (m), test PSNR of the
model and of its PLY (plain, and at each photo's exposure: `psnr_matched`), SSIM, seconds per
training iteration. Finished runs are reused from their
folders (delete one to train it again)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENES = ("demo", "city")


def scene_dir(name: str, base: Path) -> Path:
    """The scene, made once under `base`."""
    from core.demo_scene import CITY, DemoSpec, write_demo_scene

    d = base / f"scene_{name}"
    if not (d / "demo.json").is_file():
        write_demo_scene(d, DemoSpec(**(CITY if name == "city" else {})))
    return d


def row(name: str, run: Path, wall_s: float) -> dict:
    m = json.loads((run / "metrics.json").read_text())
    mm = m["mesh"]
    r3 = lambda x: None if x is None else round(float(x), 3)
    out = {"scene": name, "gsd_m": r3(mm.get("gsd", 0) / mm.get("metre", 1.0)), "wall_s": round(wall_s)}
    for k in ("0.25", "0.5", "1"):
        for q in ("precision", "recall", "fscore"):
            out[f"{q}@{k}gsd"] = r3(mm.get(f"{q}@{k}gsd"))
        out[f"fscore@{k}gsd_walls"] = r3(mm.get(f"fscore@{k}gsd_walls"))
    out.update(
        recall_walls_1gsd=r3(mm.get("recall@1gsd_walls")),
        fscore_flat_1gsd=r3(mm.get("fscore@1gsd_flat")),
        accuracy_median_m=r3(mm.get("accuracy_median")),
        completeness_median_m=r3(mm.get("completeness_median")),
        psnr=r3(m.get("psnr")),
        ply_psnr=r3(m.get("ply_psnr")),
        psnr_matched=r3(m.get("psnr_matched")),
        ply_psnr_matched=r3(m.get("ply_psnr_matched")),
        ssim=r3(m.get("ssim")),
    )
    res = [json.loads((run / "blocks" / str(b) / "result.json").read_text()) for b in m["blocks"]]
    its = [r.get("iterations") for r in res]
    secs = [r.get("train_seconds") for r in res]
    if all(its) and all(secs):
        out["s_per_iteration"] = round(sum(secs) / sum(its), 4)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_geometry")
    ap.add_argument("--cells", nargs=2, type=int, default=[2, 2], metavar=("X", "Y"), help="blocks")
    ap.add_argument("--set", action="append", default=[], help="a config override for every run")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    import yaml

    for name in a.scenes:
        d = scene_dir(name, a.out)
        cells = "" if a.cells == [2, 2] else f"_{a.cells[0]}x{a.cells[1]}"
        run = a.out / f"run_{name}_{a.iterations}{cells}"
        cfg = a.out / f"{name}.yaml"
        cfg.write_text(
            yaml.safe_dump(
                {
                    "scene": {
                        "colmap": str(d / "sparse" / "0"),
                        "images": str(d / "images"),
                        "gt_mesh": str(d / "gt_mesh.ply"),
                        "test_every": 8,
                    },
                    "partition": {"cells": a.cells},
                    "train": {"iterations": a.iterations},
                    "cluster": {"workers": 2},
                    "output": str(run),
                }
            )
        )
        t0 = time.time()
        if not (run / "metrics.json").is_file():
            cmd = [sys.executable, "-m", "orchestrator.cli", "run", str(cfg), "-q"]
            for s in a.set:
                cmd += ["--set", s]
            subprocess.run(cmd, cwd=ROOT, check=True)
        print(json.dumps(row(name, run, time.time() - t0) | {"cells": a.cells}), flush=True)


if __name__ == "__main__":
    main()
