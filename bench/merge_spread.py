"""How the merge and the evaluation spread over a cluster: a finished run's merge + TSDF and eval
done again by the driver alone, and as Ray tasks on a local cluster of N one-core nodes (a head
with no CPU, N nodes of one CPU each, every node's processes pinned to a core of its own and
every process to one thread), as N one-core machines would run them. Wall time of each stage,
the driver's peak RSS (its VmHWM) and the task workers' (theirs, read before the cluster stops).

    .venv/bin/python -m bench.merge_spread CONFIG --nodes 0 2     # 0 = the driver alone
    .venv/bin/python -m bench.scale 400 --iterations 100 --merge-nodes 0 2

One JSON line per case; a case runs in a child process of its own."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CASE = r"""
import json, os, sys, time
from pathlib import Path
nodes = int(sys.argv[2])
cores = sorted(os.sched_getaffinity(0))
cluster = None
if nodes:
    import psutil, ray
    from ray.cluster_utils import Cluster
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    added = [cluster.add_node(num_cpus=1) for _ in range(nodes)]
    cluster.wait_for_nodes()
    for i, node in enumerate(added):  # the node's raylet and what it has started: one core
        for _, proc in node.live_processes():
            try:
                p = psutil.Process(proc.pid)
                for q in [p, *p.children(recursive=True)]:
                    q.cpu_affinity([cores[i % len(cores)]])
            except psutil.Error:
                pass
    ray.init(address=cluster.address, log_to_driver=False)
os.sched_setaffinity(0, {cores[0]})
import torch
torch.set_num_threads(1)
from core.config import load_config
from core.memory import peak_rss_mb
from core.scene import scene_from_config
from orchestrator.stages import stage_eval, stage_merge
from planner.plan import load_plan
cfg = load_config(sys.argv[1])
scene, plan = scene_from_config(cfg, tracks=False), load_plan(cfg.output)  # as `eval` loads it
t0 = time.perf_counter()
stage_merge(cfg, scene, plan, cfg.output, force=True, quiet=True)
t1 = time.perf_counter()
m = stage_eval(cfg, scene, plan, cfg.output, quiet=True)
t2 = time.perf_counter()
info = json.load(open(Path(cfg.output) / "merged" / "merge.json"))
workers = []
if nodes:
    import psutil
    for p in psutil.process_iter(["name", "cmdline"]):
        if p.pid == os.getpid():  # (this script's own text names the worker script)
            continue
        if (p.info["name"] or "").startswith("ray::") or "default_worker.py" in " ".join(p.info["cmdline"] or []):
            try:
                hwm = [l for l in open(f"/proc/{p.pid}/status") if l.startswith("VmHWM")][0]
                workers.append(round(int(hwm.split()[1]) / 1024, 1))
            except (OSError, IndexError):
                pass
    ray.shutdown()
    cluster.shutdown()
mesh = m.get("mesh") or {}
print("CASE", json.dumps({
    "merge_s": round(t1 - t0, 2), "eval_s": round(t2 - t1, 2), "merge_eval_s": round(t2 - t0, 2),
    "driver_peak_rss_mb": round(peak_rss_mb(), 1), "worker_peak_rss_mb": max(workers, default=None),
    "workers": len(workers), "tiles": info["tsdf"].get("tiles"), "frame_renders": info["tsdf"].get("frame_renders"), "tile_nodes": info["tsdf"].get("tile_nodes"),
    "eval_nodes": m.get("eval_nodes"), "voxel": info["tsdf"].get("voxel"), "frame_scale": info["tsdf"].get("frame_scale"),
    "triangles": info.get("mesh_triangles"), "psnr": m.get("psnr"), "fscore_tau": mesh.get("fscore@tau"),
    "fscore_1gsd": mesh.get("fscore@1gsd")}), flush=True)
"""


def case(config: Path, nodes: int) -> dict:
    """One case in a child process (OMP and MKL at one thread there and in the cluster it starts)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "RAY_AUTH_MODE": "token"}
    r = subprocess.run(
        [sys.executable, "-c", CASE, str(config), str(nodes)], cwd=ROOT, env=env, capture_output=True, text=True
    )
    if r.returncode != 0:
        raise SystemExit(f"merge_spread: the case with {nodes} node(s) failed:\n{r.stderr[-3000:]}")
    line = next(l for l in reversed(r.stdout.splitlines()) if l.startswith("CASE "))
    return {"nodes": nodes, **json.loads(line[5:])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path, help="the config of a run whose blocks are trained")
    ap.add_argument("--nodes", type=int, nargs="+", default=[0, 2], help="0 = the driver alone")
    a = ap.parse_args()
    rows = []
    for n in a.nodes:
        rows.append({"bench": "merge_spread", **case(a.config, n)})
        print(json.dumps(rows[-1]), flush=True)
    base = next((r for r in rows if r["nodes"] == 0), None)
    if base:
        for r in rows:
            if r["nodes"]:
                print(
                    f"{r['nodes']} node(s): merge + eval {base['merge_eval_s'] / r['merge_eval_s']:.2f}x the driver's speed"
                )


if __name__ == "__main__":
    main()
