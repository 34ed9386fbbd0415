"""Parallel speed-up: the demo scene with 2 block workers against 1 on this machine.
Wall-clock of the training stage from the journal, and scheduling overhead per block (time from
submission to done that is not spent in train_block) as a fraction of block time. One JSON line
per worker count, then the ratio. `--iterations N` shortens training (default: the demo's)."""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def one(workers, iterations, tmp):
    from orchestrator.journal import read_events

    cfg = yaml.safe_load((ROOT / "configs" / "demo.yaml").read_text())
    for k in ("colmap", "images", "gt_mesh"):
        cfg["scene"][k] = str((ROOT / "configs" / cfg["scene"][k]).resolve())
    cfg["cluster"]["workers"] = workers
    if iterations:
        cfg["train"]["iterations"] = iterations
    run = Path(tmp) / f"w{workers}"
    cfg["output"] = str(run)
    p = Path(tmp) / f"w{workers}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "run", str(p), "--quiet"], cwd=ROOT, check=True, capture_output=True
    )
    ev = read_events(run)
    t_start = next(e["time"] for e in ev if e["event"] == "stage_started" and e.get("stage") == "train")
    t_done = next(e["time"] for e in ev if e["event"] == "stage_done" and e.get("stage") == "train")
    over = []
    for b in {e["block"] for e in ev if e["event"] == "submitted"}:
        sub = next(e["time"] for e in ev if e["event"] == "submitted" and e["block"] == b)
        done = next(e["time"] for e in ev if e["event"] == "done" and e["block"] == b)
        res = json.loads((run / "blocks" / str(b) / "result.json").read_text())
        over.append(((done - sub) - res["train_seconds"]) / (done - sub))
    return t_done - t_start, over


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=None)
    a = ap.parse_args()
    if not (ROOT / ".demo/scene/demo.json").exists():
        subprocess.run([sys.executable, "-m", "orchestrator.cli", "demo-scene", str(ROOT / ".demo/scene")], check=True)
    with tempfile.TemporaryDirectory() as tmp:
        res = {}
        for w in (1, 2):
            wall, over = one(w, a.iterations, tmp)
            res[w] = wall
            print(
                json.dumps(
                    {
                        "bench": "parallel",
                        "workers": w,
                        "train_wall_s": round(wall, 1),
                        "overhead_per_block_max": round(max(over), 4),
                        "overhead_per_block_mean": round(sum(over) / len(over), 4),
                    }
                ),
                flush=True,
            )
        print(json.dumps({"bench": "parallel", "speedup_2_vs_1": round(res[1] / res[2], 2)}), flush=True)


if __name__ == "__main__":
    main()
