"""Scale benchmark: validate, plan, train, merge + TSDF and eval on the survey scene of
N full-size distorted photos, each stage in its own process, with wall time and the peak RSS of
every process read from the processes themselves (the kernel's VmHWM / wait4's ru_maxrss; block
actors report theirs, with their image cache hit rate).

    .venv/bin/python -m bench.scale 2000            # makes bench/.scale/2000 on first use
    .venv/bin/python -m bench.scale 250 --iterations 200
    .venv/bin/python -m bench.scale 2000 --resume   # after a stop: blocks go on from their checkpoints
    .venv/bin/python -m bench.scale 400 --iterations 100 --threads 1 --merge-nodes 0 2

`--merge-nodes` then does the merge and eval again (`bench.merge_spread`): by the driver alone
(0) and as Ray tasks on N one-core nodes, every process at one thread (`--threads 1` holds the
training actors to one too: `cluster.cpus_per_worker`).

Prints one JSON line per stage and a table with the targets next to the figures."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
CLI = [PY, "-m", "orchestrator.cli"]


def timed(cmd: list[str], env=None) -> tuple[float, float, int, str]:
    """(seconds, peak RSS MB of the child, exit code, stderr tail)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = p.communicate()
    return time.perf_counter() - t0, _peak_from(out), p.returncode, (out + err)[-3000:]


def _peak_from(out: str) -> float:
    for line in reversed(out.splitlines()):
        if line.startswith("PEAK_RSS_MB"):
            return float(line.split()[1])
    return float("nan")


LOAD = (
    "import sys, time; t = time.perf_counter();"
    "from core.config import load_config; from core.scene import scene_from_config; from core.memory import peak_rss_mb;"
    "s = scene_from_config(load_config({cfg!r})); print('LOAD_S', time.perf_counter() - t);"
    "print('PEAK_RSS_MB', peak_rss_mb()); print('SIZES', len(s.cameras), len(s.points), len(s.track_cams))"
)
WRAP = (
    "import runpy, sys; sys.argv = {argv!r};\n"
    "from core.memory import peak_rss_mb\n"
    "try:\n    runpy.run_module('orchestrator.cli', run_name='__main__')\n"
    "except SystemExit as e:\n    code = e.code\nelse:\n    code = 0\n"
    "print('PEAK_RSS_MB', peak_rss_mb(), flush=True); sys.exit(code)"
)


def cli(args: list[str]):
    """Run a CLI command in a child that prints its own peak RSS at exit."""
    return timed([PY, "-c", WRAP.format(argv=["giga-orchestrate", *args], root=str(ROOT))])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", type=int, help="number of photos")
    ap.add_argument("--size", default="4000x3000", help="stored photo size")
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--cells", default="4,2", help="partition cells (8 blocks)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="cluster.cpus_per_worker (default: the config's)")
    ap.add_argument("--merge-nodes", type=int, nargs="*", default=[], help="bench.merge_spread cases afterwards")
    ap.add_argument("--downscale", type=int, default=4)
    ap.add_argument("--cache-mb", type=int, default=512)
    ap.add_argument("--budget-mb", type=int, default=1500, help="merge.memory_budget_mb")
    ap.add_argument("--scenes", type=Path, default=ROOT / "bench" / ".scale")
    ap.add_argument(
        "--resume",
        action="store_true",
        help="keep the run directory and its plan: blocks go on from their checkpoints (a run longer "
        "than one sitting); the actors' figures then cover the resumed part only",
    )
    a = ap.parse_args()
    scene = a.scenes / f"{a.n}-{a.size}"
    rows = []

    def emit(stage, seconds, peak, **kw):
        row = {
            "bench": "scale",
            "n": a.n,
            "size": a.size,
            "stage": stage,
            "seconds": round(seconds, 2),
            "peak_rss_mb": round(peak, 1) if peak == peak else None,
            **kw,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)

    if not (scene / "survey.json").is_file():
        dt, peak, rc, tail = cli(["demo-scene", str(scene), "--cameras", str(a.n), "--size", a.size])
        assert rc == 0, tail
        emit(
            "make scene",
            dt,
            peak,
            **{
                k: v
                for k, v in json.loads((scene / "survey.json").read_text()).items()
                if k in ("n_points", "n_observations", "image_bytes")
            },
        )
    run = Path(os.environ.get("SCALE_RUN", f"/tmp/giga-scale-{a.n}"))
    cfg = scene / "bench.yaml"
    m, n = (int(x) for x in a.cells.split(","))
    cfg.write_text(
        json.dumps(
            {
                "scene": {
                    "colmap": str(scene / "sparse" / "0"),
                    "images": str(scene / "images"),
                    "gt_mesh": str(scene / "gt_mesh.ply"),
                    "downscale": a.downscale,
                    "test_every": 50,
                    "image_cache_mb": a.cache_mb,
                },
                "partition": {"cells": [m, n]},
                "train": {"iterations": a.iterations, "log_every": 50},
                "merge": {"memory_budget_mb": a.budget_mb},
                "cluster": {"workers": a.workers, **({"cpus_per_worker": a.threads} if a.threads else {})},
                "output": str(run),
            }
        )
    )
    dt, peak, rc, tail = timed([PY, "-c", LOAD.format(root=str(ROOT), cfg=str(cfg))])
    assert rc == 0, tail
    load_s = float(next(l.split()[1] for l in tail.splitlines() if l.startswith("LOAD_S")))
    emit("scene load", load_s, peak, target="< 15 s, < 1500 MB")
    dt, peak, rc, tail = cli(["validate", str(cfg)])
    assert rc == 0, tail
    emit("validate", dt, peak, target="< 60 s")
    if not (a.resume and (run / "plan" / "plan.json").is_file()):
        import shutil

        shutil.rmtree(run, ignore_errors=True)
        dt, peak, rc, tail = cli(["plan", str(cfg), "--out", str(run)])
        assert rc == 0, tail
        emit("plan", dt, peak, target="< 30 s")
    dt, peak, rc, tail = cli(["run", str(cfg), "-q"])
    assert rc == 0, tail
    mt = json.loads((run / "metrics.json").read_text())
    st, dm = mt["stage_seconds"], mt["driver_peak_rss_mb"]
    emit("run (driver, all stages)", dt, peak)
    for k in ("train", "merge", "eval"):
        emit(
            f"{k} (driver)",
            st[k],
            dm.get(k, float("nan")),
            **({"target": f"<= {a.budget_mb} + 500 MB"} if k == "merge" else {}),
        )
    actors = {}
    for b, v in mt.get("actors", {}).items():
        actors.setdefault(v["pid"], []).append((b, v))
    for pid, bl in sorted(actors.items()):
        c = bl[-1][1]["cache"]
        hits = c["hits"] / max(1, c["hits"] + c["misses"])
        # the model with its optimizer state, as its checkpoint holds it (the largest of the actor's blocks)
        model_mb = max((run / "blocks" / b / "ckpt.pt").stat().st_size for b, _ in bl) / 2**20
        peak = max(v["peak_rss_mb"] for _, v in bl)
        bound = a.cache_mb + model_mb + 1500
        emit(
            f"actor pid {pid} (blocks {', '.join(b for b, _ in bl)})",
            sum(v["train_seconds"] or 0 for _, v in bl),
            peak,
            cache_hit_rate=round(hits, 3),
            cache_mb=round(c["bytes"] / 2**20, 1),
            model_mb=round(model_mb, 1),
            target=f"<= {a.cache_mb} MB cache + {model_mb:.0f} MB model + 1500 MB = {bound:.0f} MB: "
            f"{'met' if peak <= bound else 'NOT met'}",
        )
    emit("eval psnr", 0.0, float("nan"), psnr=mt.get("psnr"), fscore=(mt.get("mesh") or {}).get("fscore@tau"))
    from .merge_spread import case

    for nodes in a.merge_nodes:
        r = case(cfg, nodes)
        where = "the driver alone" if nodes == 0 else f"tasks on {nodes} one-core node(s)"
        emit(f"merge + eval, {where}", r.pop("merge_eval_s"), r.pop("driver_peak_rss_mb"), **r)
    print(f"\n{'stage':<42}{'seconds':>10}{'peak MB':>10}  target / notes")
    for r in rows:
        extra = ", ".join(
            f"{k}={v}" for k, v in r.items() if k not in ("bench", "n", "size", "stage", "seconds", "peak_rss_mb")
        )
        pk = f"{r['peak_rss_mb']:.0f}" if r["peak_rss_mb"] is not None else "-"
        print(f"{r['stage']:<42}{r['seconds']:>10.1f}{pk:>10}  {extra}")


if __name__ == "__main__":
    main()
