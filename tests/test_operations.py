"""Long runs and their operators: stage identity (what changes a result), raising iterations,
refused changes and --replan, the run lock, signals, and one-line failures for every case."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import ROOT, write_config
from typer.testing import CliRunner

from orchestrator.cli import app
from orchestrator.journal import read_events

pytestmark = pytest.mark.slow  # end to end, on real local Ray clusters

PY = sys.executable
CLI = [PY, "-m", "orchestrator.cli"]
runner = CliRunner()


def subfolder_scene(src: Path, dst: Path) -> Path:
    """The tiny scene with its images in two folders that reuse the same file names
    (a/00.png ... a/05.png, b/00.png ... b/06.png)."""
    import pycolmap

    shutil.copytree(src, dst)
    rec = pycolmap.Reconstruction(str(dst / "sparse" / "0"))
    ims = sorted(rec.images.values(), key=lambda im: im.name)
    for k, im in enumerate(ims):
        new = f"a/{k:02d}.png" if k < 6 else f"b/{k - 6:02d}.png"
        (dst / "images" / new).parent.mkdir(exist_ok=True)
        os.replace(dst / "images" / im.name, dst / "images" / new)
        im.name = new
    for f in (dst / "sparse" / "0").iterdir():
        f.unlink()
    rec.write_text(str(dst / "sparse" / "0"))
    return dst


@pytest.fixture(scope="module")
def done_run(tiny_scene, tmp_path_factory, ray_session):
    """One finished 2-block run (40 iterations) on the tiny scene with images in subfolders."""
    from orchestrator.run import run

    base = tmp_path_factory.mktemp("ops")
    scene = subfolder_scene(tiny_scene, base / "scene")
    cfg = write_config(base / "s.yaml", scene, base / "run", scene={"test_every": 2})
    run(cfg, quiet=True)
    return base, scene, cfg


def copy_run(done_run, tmp_path) -> tuple[Path, Path]:
    base, scene, cfg = done_run
    run_dir = tmp_path / "run"
    shutil.copytree(base / "run", run_dir)
    c = yaml.safe_load(cfg.read_text())
    c["output"] = str(run_dir)
    (run_dir / "config.yaml").write_text((run_dir / "config.yaml").read_text().replace(str(base / "run"), str(run_dir)))
    cfg2 = tmp_path / "s.yaml"
    cfg2.write_text(yaml.safe_dump(c))
    return cfg2, run_dir


def started(run_dir: Path, t0: float) -> list[dict]:
    return [e for e in read_events(run_dir) if e["time"] > t0 and e["event"] in ("started", "retried")]


def test_renders_of_same_named_images_in_subfolders_are_kept(done_run):
    base, _, _ = done_run
    renders = sorted(
        str(p.relative_to(base / "run" / "eval" / "renders"))
        for p in (base / "run" / "eval" / "renders").rglob("*.png")
    )
    # test_every 2 holds out images 0, 2, ..., 12 in name order: a/00, a/02, a/04, b/00, ..., b/06
    assert renders == ["a/00.png", "a/02.png", "a/04.png", "b/00.png", "b/02.png", "b/04.png", "b/06.png"]
    m = json.loads((base / "run" / "metrics.json").read_text())
    assert len(m["views"]) == 7


def test_no_result_edits_and_moved_data_keep_work_and_raising_iterations_continues(done_run, tmp_path):
    from orchestrator.run import run

    cfg, run_dir = copy_run(done_run, tmp_path)
    base, scene, _ = done_run
    moved = tmp_path / "moved-scene"  # the data folder moved elsewhere
    shutil.copytree(scene, moved)
    c = yaml.safe_load(cfg.read_text())
    c["scene"].update(colmap=str(moved / "sparse" / "0"), images=str(moved / "images"), gt_mesh=None, image_cache_mb=64)
    c["train"].update(log_every=5, checkpoint_every=7, iterations=60)
    cfg.write_text(yaml.safe_dump(c))
    merged_before = json.loads((run_dir / "merged" / "merge.json").read_text())
    plan_mtime = (run_dir / "plan" / "plan.json").stat().st_mtime
    t0 = time.time()
    out = run(cfg, quiet=True)
    assert (run_dir / "plan" / "plan.json").stat().st_mtime == plan_mtime  # not replanned
    st = started(run_dir, t0)
    assert sorted(e["block"] for e in st) == [0, 1]
    assert all(e["resumed_from"] == 40 for e in st), st  # no block from zero
    for b in (0, 1):
        r = json.loads((run_dir / "blocks" / str(b) / "result.json").read_text())
        assert r["iterations"] == 60 and r["resumed_from"] == 40
    merged_after = json.loads((run_dir / "merged" / "merge.json").read_text())
    assert merged_after["sources"]["blocks"] != merged_before["sources"]["blocks"]  # retrained blocks: new merge
    assert "mesh" not in out["metrics"]  # gt_mesh removed: no mesh metrics, nothing redone
    ev = [e for e in read_events(run_dir) if e["time"] > t0 and e["event"] == "run_started"]
    assert ev[0]["continued"] == {"0": 40, "1": 40} or ev[0]["continued"] == {0: 40, 1: 40}


def test_change_that_redoes_work_is_refused_then_replan(done_run, tmp_path):
    cfg, run_dir = copy_run(done_run, tmp_path)
    snap = (run_dir / "config.yaml").read_bytes()
    r = runner.invoke(app, ["run", str(cfg), "-q", "--set", "train.lambda_ncc=0.3", "--set", "partition.fork=3"])
    assert r.exit_code == 2, r.output
    assert "train.lambda_ncc: 0.15 -> 0.3" in r.output and "partition.fork: 2 -> 3" in r.output
    assert "--replan" in r.output and "Traceback" not in r.output
    assert (run_dir / "config.yaml").read_bytes() == snap  # nothing on disk changed
    r = runner.invoke(app, ["run", str(cfg), "-q", "--set", "train.iterations=20"])  # fewer than trained
    assert r.exit_code == 2 and "train.iterations: 40 -> 20" in r.output and "block 0" in r.output
    # a merge-only change is not refused: the merge is redone
    t0 = time.time()
    r = runner.invoke(app, ["run", str(cfg), "-q", "--set", "merge.trunc_voxels=5"])
    assert r.exit_code == 0, r.output
    assert not started(run_dir, t0)
    assert json.loads((run_dir / "merged" / "merge.json").read_text())["tsdf"]
    t0 = time.time()
    r = runner.invoke(app, ["run", str(cfg), "-q", "--replan", "--set", "train.lambda_ncc=0.3"])
    assert r.exit_code == 0, r.output
    sup = list((run_dir / "superseded").iterdir())
    assert len(sup) == 1 and (sup[0] / "blocks" / "0" / "result.json").is_file()  # old work kept aside
    assert all(not e["resumed_from"] for e in started(run_dir, t0))  # retrained from zero


LOCKER = r"""
import sys, time
from core.lock import RunLock
with RunLock(sys.argv[1], "run"):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_one_operator_at_a_time_and_stale_lock_taken_over(done_run, tmp_path):
    import socket

    from core.lock import LOCK_FILE, RunLock, read_lock

    cfg, run_dir = copy_run(done_run, tmp_path)
    p = subprocess.Popen([PY, "-c", LOCKER, str(run_dir), str(ROOT)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        for args in (
            ["run", str(cfg), "-q"],
            ["eval", str(run_dir)],
            ["train-block", str(run_dir), "0"],
            ["plan", str(cfg), "--out", str(run_dir)],
        ):
            r = runner.invoke(app, args)
            assert r.exit_code == 2, (args, r.output)
            assert f"pid {p.pid}" in r.output and "in use by `run`" in r.output and "Traceback" not in r.output
    finally:
        p.kill()
        p.wait()
    info = read_lock(run_dir)
    assert info["pid"] == p.pid  # SIGKILL left the lock behind
    with RunLock(run_dir, "eval") as lk:  # its process is gone: taken over
        assert lk.took_over["pid"] == p.pid
        assert read_lock(run_dir)["pid"] == os.getpid()
    assert not (run_dir / LOCK_FILE).exists()  # released on exit
    # a lock from another host is not second-guessed while it is fresh
    (run_dir / LOCK_FILE).write_text(
        json.dumps({"pid": 1, "host": socket.gethostname() + "-other", "command": "run", "since": time.time()})
    )
    r = runner.invoke(app, ["eval", str(run_dir)])
    assert r.exit_code == 2 and "-other" in r.output


def test_sigterm_checkpoints_blocks_and_rerun_resumes(tiny_scene, tmp_path):
    cfg = write_config(
        tmp_path / "s.yaml",
        tiny_scene,
        tmp_path / "run",
        train={"iterations": 3000, "checkpoint_every": 1000, "log_every": 5},
        cluster={"workers": 2},
    )
    env = {**os.environ, "RAY_AUTH_MODE": "token"}
    p = subprocess.Popen(
        CLI + ["run", str(cfg), "--quiet"],
        cwd=ROOT,
        env=env,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    run_dir = tmp_path / "run"
    try:
        t0 = time.time()
        while not all((run_dir / "blocks" / b / "progress.json").exists() for b in "01"):
            assert p.poll() is None and time.time() - t0 < 300, p.stderr.read() if p.poll() is not None else "slow"
            time.sleep(0.2)
        time.sleep(1.0)
        p.send_signal(signal.SIGTERM)  # the driver only, as `ray job stop` does
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 143, err[-3000:]
    assert "interrupted by SIGTERM" in err and "resume with: giga-orchestrate run" in err
    assert "Traceback" not in err
    ev = read_events(run_dir)
    assert any(e["event"] == "interrupted" and e.get("stage") == "run" for e in ev)
    stopped = {e["block"]: e["iteration"] for e in ev if e["event"] == "interrupted" and e.get("block") is not None}
    assert set(stopped) == {0, 1} and all(0 < it < 3000 for it in stopped.values())
    from worker.checkpoint import load

    for b, it in stopped.items():  # each block checkpointed where it stopped
        assert load(run_dir / "blocks" / str(b) / "ckpt.pt")["iteration"] == it
    assert not list(run_dir.rglob(".*.tmp"))
    r = runner.invoke(app, ["status", str(run_dir), "--json"])
    s = json.loads(r.stdout)
    assert {b["block"]: b["state"] for b in s["blocks"]} == {0: "interrupted", 1: "interrupted"}
    assert s["lock"] is None
    # a leftover temp file of a write cut short is swept on the next start; rerun resumes
    (run_dir / "blocks" / "0" / ".ckpt.pt.d3ad_x9q.tmp").write_bytes(b"x" * 1000)
    t1 = time.time()
    r = subprocess.run(
        CLI + ["run", str(cfg), "--quiet", "--set", "train.iterations=" + str(max(stopped.values()) + 30)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    st = {e["block"]: e["resumed_from"] for e in started(run_dir, t1)}
    assert st == stopped
    assert not (run_dir / "blocks" / "0" / ".ckpt.pt.d3ad_x9q.tmp").exists()
    assert not (run_dir / "stop.request").exists()


def test_train_block_sigint_checkpoints_and_exits_130(done_run, tmp_path):
    cfg, run_dir = copy_run(done_run, tmp_path)
    shutil.rmtree(run_dir / "blocks" / "1")
    c = yaml.safe_load((run_dir / "config.yaml").read_text())
    c["train"]["iterations"] = 5000  # a long one, so the signal lands mid-training
    (run_dir / "config.yaml").write_text(yaml.safe_dump(c))
    p = subprocess.Popen(
        CLI + ["train-block", str(run_dir), "1"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        t0 = time.time()
        while not (run_dir / "run.lock").exists() or time.time() - t0 < 8:
            assert p.poll() is None, p.stderr.read()
            time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err[-2000:]
    assert "checkpointed at iteration" in err and "resume with: giga-orchestrate train-block" in err
    from worker.checkpoint import load

    assert 0 < load(run_dir / "blocks" / "1" / "ckpt.pt")["iteration"] < 5000
    assert not (run_dir / "run.lock").exists()


# -- every failure one line -----------------------------------------------------------------------


def one_line(r, code: int, *needles):
    assert r.exit_code == code, r.output
    text = r.output.strip()
    assert "Traceback" not in text and len(text.splitlines()) <= 3, text
    for n in needles:
        assert n in text, text


def test_bad_inputs_are_one_line_exit_2(tiny_scene, tmp_path, ray_session):
    import pycolmap

    cfg = write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run")
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes("scene: {colmap: caf\xe9}\n".encode("latin-1"))
    for cmd in ("validate", "run", "plan"):
        one_line(runner.invoke(app, [cmd, str(bad)]), 2, "latin1.yaml", "not a UTF-8")
    one_line(
        runner.invoke(app, ["validate", str(cfg), "--set", "scene.test_every=1"]),
        2,
        "scene.test_every",
        "holds out every image",
    )
    one_line(runner.invoke(app, ["run", str(cfg), "--set", "partition.up=[0,0,0]"]), 2, "partition.up", "non-zero")
    one_line(runner.invoke(app, ["run", str(cfg), "-q", "--set", "partition.cells=[9,9]"]), 2, "81 cells", "13 cameras")
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    one_line(
        runner.invoke(app, ["run", str(cfg), "-q", "--set", f"scene.gt_mesh={empty}"]),
        2,
        "scene.gt_mesh",
        "no triangles",
    )
    assert not (tmp_path / "run" / "blocks").exists()  # refused before any training
    # an image name that climbs out of the image folder
    esc = tmp_path / "esc"
    shutil.copytree(tiny_scene, esc)
    rec = pycolmap.Reconstruction(str(esc / "sparse" / "0"))
    im = sorted(rec.images.values(), key=lambda x: x.name)[0]
    im.name = "../../outside.png"
    for f in (esc / "sparse" / "0").iterdir():
        f.unlink()
    rec.write_text(str(esc / "sparse" / "0"))
    cfg_esc = write_config(tmp_path / "esc.yaml", esc, tmp_path / "run-esc")
    one_line(runner.invoke(app, ["validate", str(cfg_esc)]), 2, "../../outside.png", "outside")
    # train-block with a block id the plan does not have
    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan

    c = load_config(cfg)
    stage_plan(c, scene_from_config(c), tmp_path / "run", quiet=True)
    one_line(
        runner.invoke(app, ["train-block", str(tmp_path / "run"), "7", "--config", str(cfg)]), 2, "block 7", "0 to 1"
    )


def test_merged_model_checks(done_run, tmp_path):
    cfg, run_dir = copy_run(done_run, tmp_path)
    good = (run_dir / "merged" / "model.pt").read_bytes()
    (run_dir / "merged" / "model.pt").write_bytes(good[:1000])
    one_line(runner.invoke(app, ["eval", str(run_dir)]), 2, "model.pt", "unreadable merged model")
    # `run` merges again instead of failing on it
    r = runner.invoke(app, ["run", str(cfg), "-q"])
    assert r.exit_code == 0, r.output
    assert len((run_dir / "merged" / "model.pt").read_bytes()) > 1000
    # a block retrained after the merge: eval refuses the stale merge
    res = run_dir / "blocks" / "0" / "result.json"
    d = json.loads(res.read_text())
    d["train_seconds"] += 1
    res.write_text(json.dumps(d))
    one_line(runner.invoke(app, ["eval", str(run_dir)]), 2, "block(s) 0", "merge again")


def _enospc_for(match, after: int = 0):
    """An os.write that fails with ENOSPC for files whose path contains `match` (after `after` calls)."""
    real = os.write
    calls = [0]

    def write(fd, data):
        try:
            name = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            name = ""
        if match in name:
            calls[0] += 1
            if calls[0] > after:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    return write


def test_full_disk_during_checkpoint_keeps_the_last_one(done_run, tmp_path, monkeypatch):
    from worker.checkpoint import load

    cfg, run_dir = copy_run(done_run, tmp_path)
    shutil.rmtree(run_dir / "blocks" / "1")
    c = yaml.safe_load((run_dir / "config.yaml").read_text())
    c["train"].update(iterations=30, checkpoint_every=10)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(c))
    monkeypatch.setattr(os, "write", _enospc_for(".ckpt.pt.", after=1))  # the 2nd checkpoint write fails
    r = runner.invoke(app, ["train-block", str(run_dir), "1"])
    one_line(r, 1, "no space left on the device", "free some space")
    monkeypatch.undo()
    assert load(run_dir / "blocks" / "1" / "ckpt.pt")["iteration"] == 10  # the last good one stands
    assert not list((run_dir / "blocks" / "1").glob(".*.tmp"))


def test_full_disk_during_merge_keeps_the_old_merge(done_run, tmp_path, monkeypatch):
    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_merge
    from planner.plan import load_plan

    cfg, run_dir = copy_run(done_run, tmp_path)
    before = {p.name: p.read_bytes() for p in (run_dir / "merged").iterdir()}
    monkeypatch.setattr(os, "write", _enospc_for("/.merged."))
    c = load_config(run_dir / "config.yaml")
    with pytest.raises(OSError) as ei:
        stage_merge(c, scene_from_config(c), load_plan(run_dir), run_dir, force=True, quiet=True)
    monkeypatch.undo()
    assert ei.value.errno == errno.ENOSPC
    from orchestrator.cli import failure

    msg, code = failure(ei.value)
    assert code == 1 and "no space left" in msg and "\n" not in msg
    assert {p.name: p.read_bytes() for p in (run_dir / "merged").iterdir()} == before  # untouched
    assert not [p for p in run_dir.iterdir() if p.name.startswith(".merged.")]


def test_exit_codes_and_traceback_only_with_verbose(tmp_path, monkeypatch):
    from core.errors import InputError
    from merger.merge import MergeError
    from orchestrator.cli import VERBOSE, failure
    from orchestrator.run import RunFailed
    from orchestrator.signals import Interrupted

    assert failure(InputError("x.yaml: scene.colmap: missing")) == ("x.yaml: scene.colmap: missing", 2)
    assert failure(MergeError("run/blocks/1: block 1 has not finished"))[1] == 1
    assert failure(RunFailed("block 1: error"))[1] == 1
    assert failure(Interrupted(signal.SIGTERM))[1] == 143 and failure(Interrupted(signal.SIGINT))[1] == 130
    msg, code = failure(OSError(errno.ENOSPC, "No space left on device", "/x/ckpt.pt"))
    assert code == 1 and "/x/ckpt.pt" in msg
    import orchestrator.status as st

    def boom(run_dir):
        raise RuntimeError("boom")

    monkeypatch.setattr(st, "summarize", boom)
    r = runner.invoke(app, ["status", str(tmp_path)])
    one_line(r, 1, "internal error: RuntimeError: boom", "-v")
    monkeypatch.setitem(VERBOSE, "on", False)
    r = runner.invoke(app, ["-v", "status", str(tmp_path)])
    assert r.exit_code == 1 and "Traceback" in r.output and "boom" in r.output


def test_a_finished_block_with_a_corrupt_checkpoint_is_never_stuck(done_run, tmp_path, caplog):
    """ckpt.pt of a finished block corrupt: with ckpt.prev.pt at the final iteration it stands in
    (one line says so) and the run merges; without a good one the block trains again from zero."""
    import logging

    from worker.checkpoint import load

    cfg, run_dir = copy_run(done_run, tmp_path)
    b0, b1 = run_dir / "blocks" / "0", run_dir / "blocks" / "1"
    final = load(b0 / "ckpt.pt")["iteration"]
    shutil.copyfile(b0 / "ckpt.pt", b0 / "ckpt.prev.pt")  # the previous save held the final iteration
    (b0 / "ckpt.pt").write_bytes((b0 / "ckpt.pt").read_bytes()[:2000])
    (b1 / "ckpt.prev.pt").unlink(missing_ok=True)
    (b1 / "ckpt.pt").write_bytes(b"\0" * 100)
    shutil.rmtree(run_dir / "merged")
    t0 = time.time()
    with caplog.at_level(logging.WARNING):
        r = runner.invoke(app, ["run", str(cfg), "-q"])
    assert r.exit_code == 0, r.output
    notes = [m for m in caplog.messages if "ckpt.pt is corrupt" in m]
    assert any("block 0" in m and "stands in" in m for m in notes), caplog.messages
    assert any("block 1" in m and "trained again from zero" in m for m in notes), caplog.messages
    assert load(b0 / "ckpt.pt")["iteration"] == final and list(b0.glob("ckpt.pt.corrupt-*"))
    assert [e["block"] for e in started(run_dir, t0)] == [1]  # only the block with nothing good left
    assert (run_dir / "merged" / "model.pt").is_file()


def test_plan_follows_the_change_rules_of_run(done_run, tmp_path):
    """`plan` with other cells in a folder of trained blocks: refused, listing what it would redo,
    and nothing replaced; with --replan the old plan and blocks move to superseded/."""
    cfg, run_dir = copy_run(done_run, tmp_path)
    before = (run_dir / "plan" / "plan.json").read_bytes()
    r = runner.invoke(app, ["plan", str(cfg), "--set", "partition.cells=[1,2]"])
    assert r.exit_code == 2 and "partition.cells" in r.output and "--replan" in r.output, r.output
    assert (run_dir / "plan" / "plan.json").read_bytes() == before and (run_dir / "blocks" / "0").is_dir()
    r = runner.invoke(app, ["plan", str(cfg), "--set", "partition.cells=[1,2]", "--replan"])
    assert r.exit_code == 0, r.output
    sup = list((run_dir / "superseded").iterdir())
    assert len(sup) == 1 and (sup[0] / "plan" / "plan.json").read_bytes() == before
    assert (sup[0] / "blocks" / "0" / "result.json").is_file()
    assert (run_dir / "plan" / "plan.json").read_bytes() != before


def test_the_run_stops_before_merging_a_block_far_below_the_others(done_run, tmp_path):
    """A finished block whose final training PSNR is far below its neighbours' is not merged
    silently: exit 1, one line naming it and the way out; --accept-diverged merges it."""
    cfg, run_dir = copy_run(done_run, tmp_path)
    shutil.rmtree(run_dir / "merged")
    res = run_dir / "blocks" / "1" / "result.json"
    d = json.loads(res.read_text())
    assert d["train_psnr"] > 5  # the real figure, now in every result
    d["train_psnr"] = 3.0  # under merge.min_block_psnr
    res.write_text(json.dumps(d))
    r = runner.invoke(app, ["run", str(cfg), "-q"])
    assert r.exit_code == 1, r.output
    line = r.output.strip().splitlines()[-1]
    assert "block 1" in line and "3.00 dB" in line and "--accept-diverged" in line and "Traceback" not in r.output
    assert not (run_dir / "merged").exists()
    r = runner.invoke(app, ["run", str(cfg), "-q", "--accept-diverged"])
    assert r.exit_code == 0, r.output
    assert (run_dir / "merged" / "model.pt").is_file()
