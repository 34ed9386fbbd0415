"""Watching a run and the shipped configs: plain progress lines without a terminal, `--set` and
`--out`, the config snapshot, the rerun blueprint read back, `view` stopping its server, and a
short run of every config in configs/ on the data it names."""

import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest
import yaml
from conftest import ROOT

CLI = [sys.executable, "-m", "orchestrator.cli"]


def cli(*args, timeout=600, **kw):
    return subprocess.run(CLI + [str(a) for a in args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture(scope="module")
def brighton_run(tmp_path_factory):
    """configs/brighton_beach.yaml (the real flight in tests/data), 20 iterations, stdout a pipe."""
    out = tmp_path_factory.mktemp("bb") / "run"
    r = cli(
        "run",
        ROOT / "configs" / "brighton_beach.yaml",
        "--out",
        out,
        "--set",
        "train.iterations=20",
        "--set",
        "train.log_every=5",
        "--log-every-s",
        "1",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r


@pytest.mark.slow
def test_shipped_brighton_config_validates_and_runs(brighton_run):
    assert cli("validate", ROOT / "configs" / "brighton_beach.yaml").returncode == 0
    out, r = brighton_run
    assert (out / "merged" / "gaussians.ply").is_file() and (out / "metrics.json").is_file()


@pytest.mark.slow
def test_without_a_terminal_run_prints_plain_progress_lines(brighton_run):
    _, r = brighton_run
    lines = [l for l in r.stdout.splitlines() if re.match(r"\[\s*\d+ s\] block \d", l)]
    assert lines, r.stdout[-2000:]
    done = [l for l in lines if re.search(r"block (\d)\s+done\s+it 20/20", l)]
    assert {re.search(r"block (\d)", l).group(1) for l in done} == {"0", "1"}
    # the final lines carry every block's PSNR and Gaussian count
    assert all(re.search(r"PSNR \d+\.\d\d .*\d+ Gaussians", l) for l in done)
    assert "\x1b[" not in r.stdout  # no terminal control codes in a log


@pytest.mark.slow
def test_config_snapshot_records_overrides_and_status_shows_it(brighton_run):
    out, _ = brighton_run
    snap = yaml.safe_load((out / "config.yaml").read_text())
    assert snap["train"]["iterations"] == 20 and snap["output"] == str(out)
    assert os.path.isabs(snap["scene"]["colmap"])
    s = cli("status", out, "--json")
    assert s.returncode == 0
    import json

    st = json.loads(s.stdout)
    assert st["config"]["train"]["iterations"] == 20 and st["config_file"].endswith("config.yaml")
    assert "iterations: 20" in cli("status", out).stdout


@pytest.mark.slow
def test_recording_carries_the_blueprint_and_one_series_per_block(brighton_run):
    from rerun.chunk import RrdReader

    out, _ = brighton_run
    reader = RrdReader(str(out / "run.rrd"))
    bps = reader.blueprints()
    assert bps and bps[0].application_id == "giga-orchestrate"
    bp_paths = [str(c.entity_path) for c in reader.stream(store=bps[0])]
    views = {p.split("/")[2] for p in bp_paths if p.startswith("/view/")}
    assert len(views) >= 6  # 3D, 2 plots, a render per block, table, log
    rec = next(e for e in reader.recordings())
    paths = {str(c.entity_path) for c in reader.stream(store=rec)}
    for b in (0, 1):
        assert f"/metrics/psnr/block_{b}" in paths and f"/metrics/loss/block_{b}" in paths
        assert f"/blocks/{b}/render/color" in paths
    assert "/status" in paths and "/log" in paths and "/world/camera_states" in paths


def test_set_errors_name_the_key(tmp_path):
    cfg = ROOT / "configs" / "brighton_beach.yaml"
    r = cli("run", cfg, "--out", tmp_path / "r", "--set", "train.iteratons=5", timeout=120)
    assert r.returncode == 2 and "--set train.iteratons" in r.stderr and "Traceback" not in r.stderr
    r = cli("plan", cfg, "--out", tmp_path / "r", "--set", "train.iterations=many", timeout=120)
    assert r.returncode == 2 and "--set train.iterations" in r.stderr
    r = cli("plan", cfg, "--set", "partition.cells", timeout=120)
    assert r.returncode == 2 and "key.path=value" in r.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_shipped_demo_config_runs_on_the_demo_scene(demo_scene_dir, tmp_path):
    """configs/demo.yaml names ../.demo/scene: a copy of the config beside a demo scene."""
    (tmp_path / "configs").mkdir()
    shutil.copy(ROOT / "configs" / "demo.yaml", tmp_path / "configs" / "demo.yaml")
    (tmp_path / ".demo").mkdir()
    os.symlink(demo_scene_dir, tmp_path / ".demo" / "scene")
    cfg = tmp_path / "configs" / "demo.yaml"
    assert cli("validate", cfg).returncode == 0
    r = cli(
        "run", cfg, "--set", "train.iterations=10", "--set", "partition.cells=[2,1]", "-q", "--set", "merge.voxel=0.3"
    )  # a coarse mesh: the config sets none of merge
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "runs" / "demo" / "metrics.json").is_file()


def test_every_shipped_config_has_a_test():
    names = {p.name for p in (ROOT / "configs").glob("*.yaml")}
    assert names == {"brighton_beach.yaml", "demo.yaml"}, "a new config needs a run test here"


def _rerun_servers(rrd):
    import psutil

    out = []
    for p in psutil.process_iter(["cmdline"]):
        try:
            if any(str(rrd) == a for a in (p.info["cmdline"] or [])):
                out.append(p)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return out


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_view_stops_its_server_on_exit(brighton_run, sig):
    out, _ = brighton_run
    rrd = out / "run.rrd"
    p = subprocess.Popen(CLI + ["view", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.time()
    while not _rerun_servers(rrd) and time.time() - t0 < 30:
        time.sleep(0.2)
    assert _rerun_servers(rrd), "the viewer did not start"
    time.sleep(1.5)
    p.send_signal(sig)
    p.wait(timeout=30)
    t0 = time.time()
    while _rerun_servers(rrd) and time.time() - t0 < 15:
        time.sleep(0.2)
    left = _rerun_servers(rrd)
    for q in left:
        q.kill()
    assert not left, "rerun server left running"
