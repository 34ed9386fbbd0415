"""The orchestrator on real local Ray clusters: parallel blocks, a killed worker, a killed driver,
a failed block and a removed node."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import ROOT, write_config

from orchestrator.journal import read_events

pytestmark = pytest.mark.slow  # end to end, on real local Ray clusters

PY = sys.executable
CLI = [PY, "-m", "orchestrator.cli"]


def wait_for(pred, timeout, step=0.05):
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise TimeoutError("condition not reached")


def intervals(events, block):
    s = [e["time"] for e in events if e.get("block") == block and e["event"] in ("started", "retried")]
    d = [e["time"] for e in events if e.get("block") == block and e["event"] == "done"]
    return min(s), max(d)


def rrd_verify(path):
    from orchestrator.dashboard import rerun_bin

    r = subprocess.run([rerun_bin(), "rrd", "verify", str(path)], capture_output=True, text=True)
    return r.returncode == 0


def test_two_blocks_train_in_parallel(ray_session, tiny_scene, tmp_path):
    from orchestrator.run import run

    cfg = write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run", train={"iterations": 80})
    run(cfg, quiet=True)
    ev = read_events(tmp_path / "run")
    a0, b0 = intervals(ev, 0)
    a1, b1 = intervals(ev, 1)
    assert a0 < b1 and a1 < b0, "block intervals do not overlap"
    pids = {e["pid"] for e in ev if e["event"] == "started"}
    assert len(pids) == 2
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["psnr"] > 10 and "mesh" in m and m["gaussians"] > 0
    # each held-out view also scored at its photo's exposure, and the means of those
    assert all(v["psnr_matched"] is not None for v in m["views"].values())
    assert m["psnr_matched"] == pytest.approx(np.mean([v["psnr_matched"] for v in m["views"].values()]))
    assert m["ply_psnr_matched"] is not None
    from merger.merge import load_merged_state  # the photos' mean colour behind the model, and in the PLY

    bg = load_merged_state(tmp_path / "run" / "merged" / "model.pt")["background"]
    assert bg is not None and 0 < min(bg) <= max(bg) < 1
    head = (tmp_path / "run" / "merged" / "gaussians.ply").read_bytes()[:600].decode(errors="ignore")
    assert "comment background " + " ".join(f"{x:.4f}" for x in bg) in head
    assert rrd_verify(tmp_path / "run" / "run.rrd")
    from rerun.chunk import RrdReader  # the recording reads back and holds workers' and driver's data

    reader = RrdReader(str(tmp_path / "run" / "run.rrd"))
    assert len({e.recording_id for e in reader.recordings()}) == 1  # one recording id for all processes
    paths = {str(c.entity_path) for c in reader.stream()}
    assert any("blocks/0" in p for p in paths) and any("world/cells" in p for p in paths)
    assert any("merged/gaussians" in p for p in paths)
    # a second run with the same config skips everything already done
    t0 = time.time()
    run(cfg, quiet=True)
    ev2 = [e for e in read_events(tmp_path / "run") if e["time"] > t0]
    assert {e["block"] for e in ev2 if e["event"] == "skipped"} == {0, 1}
    assert not [e for e in ev2 if e["event"] == "started"]


def test_killed_worker_resumes_from_checkpoint(ray_session, tiny_scene, tmp_path):
    from orchestrator.run import run

    cfg = write_config(
        tmp_path / "s.yaml",
        tiny_scene,
        tmp_path / "run",
        train={"iterations": 120, "checkpoint_every": 40, "log_every": 5},
    )
    res = {}
    th = threading.Thread(target=lambda: res.update(out=run(cfg, quiet=True)), daemon=True)
    th.start()
    prog = tmp_path / "run" / "blocks" / "0" / "progress.json"

    def ready():
        try:
            p = json.loads(prog.read_text())
        except (OSError, ValueError):
            return None
        return p if p["iteration"] >= 60 and (prog.parent / "ckpt.pt").exists() else None

    p = wait_for(ready, 240)
    os.kill(p["pid"], signal.SIGKILL)
    th.join(600)
    assert "out" in res, "run did not complete after the worker was killed"
    ev = read_events(tmp_path / "run")
    retried = [e for e in ev if e["event"] == "retried" and e["block"] == 0]
    assert retried and retried[0]["resumed_from"] >= 40
    assert retried[0]["pid"] != p["pid"]
    r = json.loads((tmp_path / "run" / "blocks" / "0" / "result.json").read_text())
    assert r["resumed_from"] >= 40 and r["iterations"] == 120


def test_killed_driver_rerun_resumes(tiny_scene, tmp_path):
    cfg = write_config(
        tmp_path / "s.yaml",
        tiny_scene,
        tmp_path / "run",
        train={"iterations": 100, "checkpoint_every": 20},
        cluster={"workers": 1},
    )
    env = {**os.environ, "RAY_AUTH_MODE": "token"}
    p = subprocess.Popen(
        CLI + ["run", str(cfg), "--quiet"],
        cwd=ROOT,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    blocks = tmp_path / "run" / "blocks"

    def one_done_one_partial():
        done = [b for b in (blocks / "0", blocks / "1") if (b / "result.json").exists()]
        part = [
            b for b in (blocks / "0", blocks / "1") if (b / "ckpt.pt").exists() and not (b / "result.json").exists()
        ]
        return (done[0], part[0]) if done and part else None

    try:
        done, partial = wait_for(one_done_one_partial, 300)
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    mtime = (done / "result.json").stat().st_mtime
    t0 = time.time()
    r = subprocess.run(
        CLI + ["run", str(cfg), "--quiet"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert (done / "result.json").stat().st_mtime == mtime  # not retrained
    ev = [e for e in read_events(tmp_path / "run") if e["time"] > t0]
    assert any(e["event"] == "skipped" and e["block"] == int(done.name) for e in ev)
    st = [e for e in ev if e["event"] in ("started", "retried") and e["block"] == int(partial.name)]
    assert st and st[0]["resumed_from"] and st[0]["resumed_from"] >= 20
    assert (tmp_path / "run" / "metrics.json").exists()


def test_failed_block_is_reported_and_others_finish(ray_session, tiny_scene, tmp_path):
    from orchestrator.run import RunFailed, run

    cfg = write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run", train={"iterations": 30})
    run_dir = tmp_path / "run"
    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan

    c = load_config(cfg)
    stage_plan(c, scene_from_config(c), run_dir, quiet=True)
    (run_dir / "blocks" / "1").mkdir(parents=True)
    import torch

    from worker.checkpoint import FORMAT  # a checkpoint block 1 must not resume from

    torch.save(
        {"format": FORMAT, "plan_hash": "another-plan", "config_hash": "x", "iteration": 3},
        run_dir / "blocks" / "1" / "ckpt.pt",
    )
    with pytest.raises(RunFailed, match="block 1"):
        run(cfg, quiet=True)
    assert (run_dir / "blocks" / "0" / "result.json").exists()
    ev = read_events(run_dir)
    assert any(e["event"] == "failed" and e.get("block") == 1 and "another plan" in e.get("error", "") for e in ev)
    (run_dir / "blocks" / "1" / "ckpt.pt").unlink()
    run(cfg, quiet=True)  # rerunning the command resumes
    assert (run_dir / "blocks" / "1" / "result.json").exists()


MULTINODE = r"""
import json, sys, threading, time
from pathlib import Path
import ray
from ray.cluster_utils import Cluster
from orchestrator.run import run
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
n1 = cluster.add_node(num_cpus=1)
n2 = cluster.add_node(num_cpus=1)
cluster.wait_for_nodes()
ray.init(address=cluster.address, log_to_driver=False)
cfg, run_dir = sys.argv[1], Path(sys.argv[2])
removed = {}
def remover():
    prog = run_dir / "blocks"
    while True:
        for p in prog.glob("*/progress.json"):
            try:
                d = json.loads(p.read_text())
            except ValueError:
                continue
            if d["iteration"] >= 40 and (p.parent / "ckpt.pt").exists():
                node = ray.get_runtime_context()
                # remove the node that runs this block
                for n in (n1, n2):
                    if n.node_id == _node_of(int(p.parent.name)):
                        cluster.remove_node(n)
                        removed["node"] = n.node_id
                        removed["block"] = int(p.parent.name)
                        return
        time.sleep(0.05)
def _node_of(block):
    from orchestrator.journal import read_events
    ev = [e for e in read_events(run_dir) if e.get("block") == block and e["event"] in ("started", "retried")]
    return ev[-1]["node_id"] if ev else None
th = threading.Thread(target=remover, daemon=True); th.start()
out = run(cfg, quiet=True)
print(json.dumps({"removed": removed, "psnr": out["metrics"].get("psnr")}))
ray.shutdown(); cluster.shutdown()
"""


def test_node_removed_mid_block(tiny_scene, tmp_path):
    cfg = write_config(
        tmp_path / "s.yaml",
        tiny_scene,
        tmp_path / "run",
        train={"iterations": 150, "checkpoint_every": 20},
        cluster={"workers": 2, "max_retries": 3},
    )
    script = tmp_path / "multinode.py"
    script.write_text(MULTINODE)
    r = subprocess.run(
        [PY, str(script), str(cfg), str(tmp_path / "run"), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "RAY_AUTH_MODE": "token"},
    )
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["removed"], "no node was removed"
    b = out["removed"]["block"]
    ev = read_events(tmp_path / "run")
    nodes = [e["node_id"] for e in ev if e.get("block") == b and e["event"] in ("started", "retried")]
    assert len(nodes) >= 2 and nodes[-1] != out["removed"]["node"]
    res = json.loads((tmp_path / "run" / "blocks" / str(b) / "result.json").read_text())
    assert res["resumed_from"] >= 20
