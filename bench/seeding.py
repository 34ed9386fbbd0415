"""What coverage seeding's depth sweep costs a block's setup on the scale scene (issues 12, 13).

Sets up block 0 of a `bench/scale.py N` run (its plan must exist, in /tmp/giga-scale-N or
$SCALE_RUN) with `train.coverage_sweep` off and on, each in a fresh process, and prints one JSON
line per case: setup seconds, the process's peak RSS, anchors, cells swept and settled.

    .venv/bin/python bench/seeding.py 1000"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import json, sys, tempfile, time
sys.path.insert(0, {root!r})
from pathlib import Path
import worker.coverage as cov
from core.config import load_config
from core.memory import peak_rss_mb
from core.scene import scene_from_config
from worker.train import BlockTrainer
cfg = load_config({cfg!r})
cfg.train.coverage_sweep = {sweep!r}
scene = scene_from_config(cfg)
calls = []
sweep = cov.sweep_depth
def counted(*a, **k):
    out = sweep(*a, **k)
    calls.append((len(a[0]), int(out[1].sum())))
    return out
cov.sweep_depth = counted
t = time.perf_counter()
with tempfile.TemporaryDirectory() as d:
    bt = BlockTrainer(Path({plan!r}), 0, scene, cfg, Path(d))
print(json.dumps({{"setup_s": round(time.perf_counter() - t, 1), "peak_rss_mb": round(peak_rss_mb(), 1),
                  "anchors": bt.model.num_anchors, "photos": len(bt.views),
                  "cells_swept": sum(n for n, _ in calls), "cells_settled": sum(s for _, s in calls)}}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", type=int)
    ap.add_argument("--size", default="4000x3000")
    ap.add_argument("--scenes", type=Path, default=ROOT / "bench" / ".scale")
    a = ap.parse_args(argv)
    cfg = a.scenes / f"{a.n}-{a.size}" / "bench.yaml"
    plan = Path(os.environ.get("SCALE_RUN", f"/tmp/giga-scale-{a.n}")) / "plan"
    if not cfg.is_file() or not (plan / "plan.json").is_file():
        sys.exit(f"{cfg} or {plan}/plan.json missing: run `bench/scale.py {a.n}` first")
    for sweep in (False, True):
        p = subprocess.run(
            [sys.executable, "-c", CHILD.format(root=str(ROOT), cfg=str(cfg), sweep=sweep, plan=str(plan))],
            capture_output=True,
            text=True,
        )
        if p.returncode:
            sys.exit(p.stderr[-2000:])
        row = {"bench": "seeding", "n": a.n, "coverage_sweep": sweep, **json.loads(p.stdout.strip().splitlines()[-1])}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
