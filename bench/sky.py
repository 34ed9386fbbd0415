"""Sky and far field (issue 13): the demo district flown low, so that its oblique photos show sky
over the buildings, trained with and without `train.skip_far_field` (and without it at a second
seed, for the run-to-run spread), over the ground backdrop. One JSON line per run: test PSNR per
view, over the far pixels of each view, the fraction of training pixels that are far before and
after the anchor test, and whether the merge built a sky map.

    .venv/bin/python bench/sky.py                 # three runs of about 8 minutes on 2 cores

Finished runs are reused from their folders under --out (delete one to train it again)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RUNS = {"true": ("true", 0), "false": ("false", 0), "seed1": ("false", 1)}


def config(out: Path, name: str, skip: str, seed: int, iterations: int) -> Path:
    text = f"""scene:
  colmap: {out}/scene/sparse/0
  images: {out}/scene/images
  downscale: 1
  test_every: 6
  background: ground
partition:
  cells: [1, 1]
train:
  iterations: {iterations}
  skip_far_field: {skip}
cluster:
  workers: 1
output: {out}/run_{name}
""" + (f"seed: {seed}\n" if seed else "")
    p = out / f"c_{name}.yaml"
    p.write_text(text)
    return p


def score(run: Path) -> dict:
    import torch

    from core.config import load_config
    from core.scene import scene_from_config
    from merger.merge import load_merged
    from orchestrator.stages import training_indices
    from planner.align import apply
    from planner.plan import load_plan
    from worker.ground import far_field, far_pixels, ground_height
    from worker.train import plan_views

    cfg = load_config(run / "config.yaml")
    scene, plan = scene_from_config(cfg), load_plan(run)
    m = load_merged(run / "merged" / "model.pt", cfg)
    h = ground_height(apply(np.asarray(plan.T), scene.points))
    with np.load(run / "plan" / plan.blocks[0].anchor_file) as z:
        planned = torch.from_numpy(z["xyz"]).float()
    tot = far_all = far_left = 0
    for v in plan_views(scene, plan, training_indices(scene, cfg)):
        a, b = far_pixels(v, h), far_field(v, h, planned, cfg.train.coverage_cell)
        tot, far_all, far_left = tot + a.numel(), far_all + int(a.sum()), far_left + int(b.sum())
    views = []
    for v in plan_views(scene, plan, scene.held_out(cfg.scene)):
        gt = scene.image(v.index)
        with torch.no_grad():
            out = m.render(v).image.clamp(0, 1).numpy()
        far = far_pixels(v, h).numpy()
        err = ((out - gt) ** 2).mean(-1)
        p = lambda msk: round(float(-10 * np.log10(err[msk].mean())), 2) if msk.any() else None
        views.append(
            {
                "view": scene.cameras[v.index].name,
                "psnr": p(np.ones_like(far)),
                "far_frac": round(float(far.mean()), 3),
                "psnr_far": p(far),
            }
        )
    return {
        "test_psnr": round(float(np.mean([x["psnr"] for x in views])), 2),
        "views": views,
        "train_far_frac": round(far_all / tot, 4),
        "train_far_frac_after_anchors": round(far_left / tot, 4),
        "sky_map": m.backdrop is not None and m.backdrop.sky_map is not None,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/sky"))
    ap.add_argument("--iterations", type=int, default=600)
    ap.add_argument("--only", nargs="*", default=list(RUNS), help=f"runs (of {', '.join(RUNS)})")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if not (a.out / "scene").exists():
        from core.demo_scene import DemoSpec, write_demo_scene

        write_demo_scene(a.out / "scene", DemoSpec(oblique_altitude=4.0))
    for name in a.only:
        skip, seed = RUNS[name]
        cfg = config(a.out, name, skip, seed, a.iterations)
        p = subprocess.run(
            [sys.executable, "-m", "orchestrator.cli", "run", str(cfg), "-q"], cwd=ROOT, capture_output=True, text=True
        )
        if p.returncode != 0:
            sys.exit(f"{cfg}: run failed\n{p.stderr[-2000:]}")
        print(
            json.dumps(
                {
                    "bench": "sky",
                    "run": name,
                    "skip_far_field": skip == "true",
                    "seed": seed,
                    "iterations": a.iterations,
                    **score(a.out / f"run_{name}"),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
