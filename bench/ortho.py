"""The orthophoto and DSM (`export --format ortho`): accuracy against ground truth, time, and
memory that does not grow with the raster.

    .venv/bin/python -m bench.ortho                          # the demo's ground truth as splats
    .venv/bin/python -m bench.ortho --run runs/brighton_beach   # a trained run's export

Demo cases: the demo scene (GCP-georeferenced) whose model is its exact ground truth as flat
splats every 0.1 m (`core.demo_scene.gt_splats`), rendered at the nadir GSD and at 1/4 and 1/8
of it: orthophoto PSNR and DSM error against the mesh ray-cast straight down
(`core.demo_scene.gt_ortho`, at the nadir GSD), the DSM against the SfM points, seconds and the
peak RSS of the process that renders (each case its own process). `--run`: `export RUN --format
ortho` as a user runs it, with its wall time and peak RSS and what ortho.json says. One JSON
line per case."""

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


def _child(cmd: list[str], cwd=ROOT) -> tuple[float, float, int]:
    """Run `cmd`: (seconds, its peak RSS in MB, exit code)."""
    t0 = time.time()
    p = subprocess.Popen(cmd, cwd=cwd)
    _, status, ru = os.wait4(p.pid, 0)
    return time.time() - t0, ru.ru_maxrss / 1024, os.waitstatus_to_exitcode(status)


def demo_case(scene_dir: Path, run: Path, factor: int, out: Path) -> None:
    """One demo case in this process; writes its JSON to `out`."""
    import numpy as np
    import rasterio
    import yaml

    from core.config import load_config
    from core.demo_scene import DemoSpec, gt_ortho, gt_splats
    from core.scene import scene_from_config
    from merger.ortho import nadir_gsd, write_ortho
    from merger.ply import write_ply
    from orchestrator.stages import stage_plan
    from planner.align import apply
    from planner.plan import load_plan

    cfgp = run.parent / "scene.yaml"
    if not (run / "plan" / "plan.json").is_file():
        scene = {"colmap": str(scene_dir / "sparse/0"), "images": str(scene_dir / "images")}
        scene["gcps"] = str(scene_dir / "gcp_list.txt")
        cfgp.write_text(yaml.safe_dump({"scene": scene, "partition": {"cells": [1, 1]}, "output": str(run)}))
        cfg = load_config(cfgp)
        plan = stage_plan(cfg, scene_from_config(cfg), run, quiet=True)
        (run / "merged").mkdir(parents=True, exist_ok=True)
        write_ply(run / "merged" / "gaussians.ply", gt_splats(DemoSpec(), plan.georef.origin_, 34.0, 0.1))
    if factor == 0:  # the setup alone, so that no case's peak holds it
        return
    cfg = load_config(cfgp)
    scene = scene_from_config(cfg, check_images=False)
    plan = load_plan(run)
    gsd = nadir_gsd(scene, plan) / factor
    t0 = time.time()
    info = write_ortho(run / "merged" / "gaussians.ply", plan, apply(plan.world, scene.points), run / f"x{factor}", gsd)
    sec = time.time() - t0
    row = {
        "case": f"demo_gsd/{factor}",
        "gsd_m": round(gsd, 4),
        "size": info["size"],
        "splats": info["splats"],
        "seconds": round(sec, 1),
        "covered": round(info["covered"], 3),
        "dsm_vs_points_median_abs_m": round(info["dsm_vs_points"]["median_abs"], 4),
        "dsm_vs_points_n": info["dsm_vs_points"]["n"],
    }
    if factor == 1:
        with rasterio.open(info["ortho"]) as o, rasterio.open(info["dsm"]) as d:
            rgba, dsm, tf = o.read(), d.read(1), o.transform
        rgb, z = gt_ortho(DemoSpec(), tf.c, tf.f, tf.a, rgba.shape[2], rgba.shape[1], info["crs"])
        inner = rgba[3] > 250
        img = np.moveaxis(rgba[:3], 0, -1) / 255.0
        row["psnr_vs_gt"] = round(float(-10 * np.log10(((img - rgb) ** 2)[inner].mean())), 2)
        dz = np.abs(dsm - z)[inner & (dsm != -9999)]
        row["dsm_vs_gt_median_abs_m"] = round(float(np.median(dz)), 4)
        row["dsm_vs_gt_within_1gsd"] = round(float((dz < gsd).mean()), 4)
    out.write_text(json.dumps(row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a finished run to export (default: the demo cases)")
    ap.add_argument("--case", nargs=3, help=argparse.SUPPRESS)  # scene run factor: one demo case
    a = ap.parse_args()
    if a.case:
        scene, run, factor = a.case
        demo_case(Path(scene), Path(run), int(factor), Path(run) / f"case{factor}.json")
        return
    if a.run:
        with tempfile.TemporaryDirectory() as tmp:
            sec, rss, rc = _child(
                [
                    sys.executable,
                    "-m",
                    "orchestrator.cli",
                    "export",
                    str(a.run),
                    "--format",
                    "ortho",
                    "-q",
                    "--out",
                    tmp,
                ]
            )
            info = json.loads((Path(tmp) / "ortho.json").read_text()) if rc == 0 else {}
        row = {"case": f"run:{a.run.name}", "rc": rc, "seconds": round(sec, 1), "peak_rss_mb": round(rss)}
        row.update({k: info.get(k) for k in ("crs", "gsd", "size", "covered", "height_range", "splats")})
        row["dsm_vs_points"] = info.get("dsm_vs_points")
        print(json.dumps(row), flush=True)
        return
    from core.demo_scene import write_demo_scene

    with tempfile.TemporaryDirectory() as tmp:
        scene, run = Path(tmp) / "scene", Path(tmp) / "run"
        write_demo_scene(scene)
        _child([sys.executable, "-m", "bench.ortho", "--case", str(scene), str(run), "0"])
        for factor in (1, 4, 8):
            sec, rss, rc = _child([sys.executable, "-m", "bench.ortho", "--case", str(scene), str(run), str(factor)])
            row = json.loads((run / f"case{factor}.json").read_text()) if rc == 0 else {"case": f"demo_gsd/{factor}"}
            row.update(rc=rc, process_seconds=round(sec, 1), peak_rss_mb=round(rss))
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
