"""Do the defaults diverge on some blocks? Runs the pipeline through the CLI over scenes, cell
layouts and seeds, and reads every block's journal: the largest ratio of a logged loss to the
running minimum before it, the guard trips, recoveries and the final training PSNR. One JSON
line per block; a block whose loss ever rose 10x above its running minimum is flagged.

    .venv/bin/python -m bench.divergence                                  # the sweep (hours)
    .venv/bin/python -m bench.divergence --scenes demo --cells 2x1 --seeds 1 --iterations 1000
    .venv/bin/python -m bench.divergence --scenes city72 --cells 2x1 --seeds 0 --iterations 1000
    .venv/bin/python -m bench.divergence --score runs/demo                # a finished run folder"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = {"demo": ROOT / "configs" / "demo.yaml", "brighton": ROOT / "configs" / "brighton_beach.yaml"}
# a scene like the one the blocks diverged on: 72 photos of 320x240 over the second synthetic
# district (`core.demo_scene.CITY`: tall buildings, narrow streets, a slope); made under --out
CITY72 = dict(width=320, height=240, focal=250.0, grid=6, n_oblique=36)


def config_for(scene: str, out: Path) -> Path:
    """The config of a scene of the sweep (city72 made once under `out`)."""
    if scene in CONFIGS:
        return CONFIGS[scene]
    from core.demo_scene import CITY, DemoSpec, write_demo_scene

    d = out / "scene_city72"
    out.mkdir(parents=True, exist_ok=True)
    if not (d / "demo.json").is_file():
        write_demo_scene(d, DemoSpec(**{**CITY, **CITY72}))
    cfg = out / "city72.yaml"
    cfg.write_text(
        json.dumps(
            {
                "scene": {
                    k: str(d / v) for k, v in (("colmap", "sparse/0"), ("images", "images"), ("gt_mesh", "gt_mesh.ply"))
                }
                | {"test_every": 6},
                "partition": {"cells": [2, 1]},
                "train": {"iterations": 1000},
                "cluster": {"workers": 2},
                "output": str(out / "city72_run"),
            }
        )
    )
    return cfg


def score(run: Path, **tags) -> list[dict]:
    """One line per block of a run folder, from its journals."""
    from orchestrator.journal import read_events

    ev = read_events(run)
    out = []
    for b in sorted({e["block"] for e in ev if e.get("block") is not None}):
        prog = [e for e in ev if e.get("block") == b and e["event"] == "progress" and "loss" in e]
        worst, at, low = 0.0, None, float("inf")
        for e in prog:
            if e["loss"] > 0 and low < float("inf") and e["loss"] / low > worst:
                worst, at = e["loss"] / low, e["iteration"]
            low = min(low, e["loss"])
        trips = [e for e in ev if e.get("block") == b and e["event"] == "guard_trip"]
        res = run / "blocks" / str(b) / "result.json"
        r = json.loads(res.read_text()) if res.is_file() else {}
        out.append(
            {
                "bench": "divergence",
                **tags,
                "block": b,
                "logs": len(prog),
                "max_loss_over_running_min": round(worst, 2),
                "at_iteration": at,
                "flagged": worst >= 10,
                "guard_trips": [{k: e.get(k) for k in ("iteration", "guard", "detail", "restored_to")} for e in trips],
                "recoveries": r.get("recoveries"),
                "train_psnr": r.get("train_psnr"),
                "test_psnr": r.get("test_psnr"),
            }
        )
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["demo", "brighton"], choices=sorted([*CONFIGS, "city72"]))
    ap.add_argument("--cells", nargs="+", default=["2x1", "2x2", "3x1"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--iterations", nargs="+", type=int, default=[1000, 3000])
    ap.add_argument("--out", type=Path, default=Path("/tmp/giga_divergence"))
    ap.add_argument("--score", type=Path, help="only read this finished run folder")
    args = ap.parse_args(argv)
    if args.score:
        for line in score(args.score, folder=str(args.score)):
            print(json.dumps(line), flush=True)
        return
    for scene in args.scenes:
        for cells in args.cells:
            for seed in args.seeds:
                for iters in args.iterations:
                    run = args.out / f"{scene}_{cells}_s{seed}_{iters}"
                    m, n = cells.split("x")
                    sets = [f"partition.cells=[{m},{n}]", f"seed={seed}", f"train.iterations={iters}"]
                    cmd = [
                        sys.executable,
                        "-m",
                        "orchestrator.cli",
                        "run",
                        str(config_for(scene, args.out)),
                        "--out",
                        str(run),
                        "-q",
                    ]
                    p = subprocess.run(
                        cmd + [x for s in sets for x in ("--set", s)], cwd=ROOT, capture_output=True, text=True
                    )
                    tags = {"scene": scene, "cells": cells, "seed": seed, "iterations": iters, "rc": p.returncode}
                    for line in score(run, **tags):
                        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
