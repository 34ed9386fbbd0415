"""3D Tiles export (`export --format 3dtiles`): time, peak RSS of the exporting process, tiles
and bytes on disk.

    .venv/bin/python -m bench.tiles                         # the demo's ground truth as splats
    .venv/bin/python -m bench.tiles --run runs/demo         # a trained run's merged model

Demo cases: the demo scene (GCP-georeferenced, 2x2 cells) whose merged/gaussians.ply is its
ground truth as flat splats every 0.3, 0.15 and 0.1 m (`core.demo_scene.gt_splats`): the PLY
path, which reads the PLY whole. `--run`: the export a user runs on a finished run (from
merged/model.pt, one block at a time). Each export is its own process, run through the CLI;
one JSON line per case."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-c", "from orchestrator.cli import app; app()"]


def _child(cmd: list[str]) -> tuple[float, float, int, str]:
    """Run `cmd`: (seconds, its peak RSS in MB, exit code, its output)."""
    t0 = time.time()
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = p.stdout.read()
    _, status, ru = os.wait4(p.pid, 0)
    return time.time() - t0, ru.ru_maxrss / 1024, os.waitstatus_to_exitcode(status), out


def _tiles(d: Path) -> dict:
    glbs = list((d / "tiles").glob("*.glb"))
    mesh = list((d / "mesh").glob("*.glb"))
    return {
        "tiles": len(glbs),
        "tiles_mb": round(sum(f.stat().st_size for f in glbs) / 2**20, 2),
        "mesh_mb": round(sum(f.stat().st_size for f in mesh) / 2**20, 2),
        "largest_tile_mb": round(max(f.stat().st_size for f in glbs) / 2**20, 2),
    }


def export(run: Path, config: Path | None, case: str, extra: dict) -> dict:
    out = run / "export" / "3dtiles"
    cmd = [*CLI, "export", str(run), "--format", "3dtiles", "-q"] + (["--config", str(config)] if config else [])
    s, rss, code, text = _child(cmd)
    if code != 0:
        raise SystemExit(f"{case}: export failed ({code}): {text.strip().splitlines()[-1] if text.strip() else ''}")
    line = [ln for ln in text.splitlines() if ln.startswith("wrote") and "Gaussians" in ln][0]
    gaussians = int(line.split(": ", 1)[1].split(" Gaussians")[0].replace(",", ""))
    return {
        "case": case,
        **extra,
        "gaussians": gaussians,
        "seconds": round(s, 2),
        "peak_rss_mb": round(rss),
        **_tiles(out),
    }


def demo_cases(tmp: Path) -> list[dict]:
    import yaml

    from core.config import load_config
    from core.demo_scene import DemoSpec, gt_splats, write_demo_scene
    from core.scene import scene_from_config
    from merger.ply import write_ply
    from orchestrator.stages import stage_plan

    scene_dir = tmp / "scene"
    write_demo_scene(scene_dir, DemoSpec())
    rows = []
    for spacing in (0.3, 0.15, 0.1):
        run = tmp / f"run_{spacing}"
        cfgp = tmp / f"s_{spacing}.yaml"
        scene = {"colmap": str(scene_dir / "sparse/0"), "images": str(scene_dir / "images")}
        scene["gcps"] = str(scene_dir / "gcp_list.txt")
        cfgp.write_text(yaml.safe_dump({"scene": scene, "partition": {"cells": [2, 2]}, "output": str(run)}))
        cfg = load_config(cfgp)
        plan = stage_plan(cfg, scene_from_config(cfg), run, quiet=True)
        (run / "merged").mkdir(parents=True, exist_ok=True)
        write_ply(run / "merged" / "gaussians.ply", gt_splats(DemoSpec(), plan.georef.origin_, 60.0, spacing))
        row = export(run, cfgp, f"demo-gt-{spacing}m", {"source": "gaussians.ply"})
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, help="a finished run folder (its merged/model.pt)")
    ap.add_argument("--append", type=Path, default=ROOT / "bench" / "results" / "tiles.jsonl")
    a = ap.parse_args()
    if a.run:
        rows = [export(a.run, None, a.run.name, {"source": "model.pt"})]
        print(json.dumps(rows[0]))
    else:
        with tempfile.TemporaryDirectory() as t:
            rows = demo_cases(Path(t))
    with open(a.append, "a") as f:
        for r in rows:
            f.write(json.dumps({**r, "date": time.strftime("%Y-%m-%d")}) + "\n")


if __name__ == "__main__":
    main()
