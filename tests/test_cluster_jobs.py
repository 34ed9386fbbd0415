"""Job submission to a two-node cluster started with `ray start` (issues 6 and 8). This module
runs before any test that starts the session's Ray cluster: a second `ray start` node would share
its default temp folder with that cluster and the job agent would not answer."""

import os
import secrets
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, write_config

from orchestrator.journal import read_events

pytestmark = pytest.mark.slow  # end to end, on real local Ray clusters

PY = sys.executable
CLI = [PY, "-m", "orchestrator.cli"]


def _free_port():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _ray_pids():
    import psutil

    out = []
    for p in psutil.process_iter(["name", "cmdline"]):
        try:
            if "ray" in (p.info["name"] or "") or any("ray::" in a for a in (p.info["cmdline"] or [])):
                out.append(p.pid)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return out


def _kill_started(temp_dir):
    """Stop only the Ray processes this test started: those that carry its temp dir and their
    children (the dashboard agent renames itself `ray::DashboardAgent`, so its command line no
    longer names the folder; left behind, it spins a core for the rest of the suite)."""
    import psutil

    procs = {}
    for proc in psutil.process_iter(["cmdline"]):
        try:
            if any(str(temp_dir) in a for a in (proc.info["cmdline"] or [])):
                for p in [proc, *proc.children(recursive=True)]:
                    procs[p.pid] = p
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    for p in procs.values():
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(list(procs.values()), timeout=10)
    return procs


def test_submit_job_two_nodes(tiny_scene, tmp_path):
    """`ray start --head` + a second `ray start --address` node, then `submit`: blocks train on both."""
    import shutil

    temp = Path("/tmp") / f"rt{os.getpid()}"  # Ray's socket paths must stay short
    shutil.rmtree(temp, ignore_errors=True)
    port, dash = _free_port(), _free_port()
    # The cluster's token travels in RAY_AUTH_TOKEN, as the README tells users: on a fresh machine
    # there is no ~/.ray/auth_token yet, and `ray start --head` refuses to start without a token.
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    env.pop("RAY_AUTH_TOKEN_PATH", None)
    ray_bin = str(Path(PY).with_name("ray"))
    before = set(_ray_pids())
    try:
        for args in (
            [
                "--head",
                f"--port={port}",
                "--dashboard-host=127.0.0.1",
                f"--dashboard-port={dash}",
                "--include-dashboard=true",
                f"--temp-dir={temp}",
            ],
            [f"--address=127.0.0.1:{port}"],
        ):
            r = subprocess.run(
                [ray_bin, "start", *args, "--num-cpus=1", "--disable-usage-stats"],
                env=env,
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert r.returncode == 0, f"ray start {args[0]}: " + r.stdout[-2000:] + r.stderr[-2000:]
        cfg = write_config(
            tmp_path / "s.yaml", tiny_scene, tmp_path / "run", train={"iterations": 40}, cluster={"workers": 2}
        )
        r = subprocess.run(
            CLI + ["submit", str(cfg), "--address", f"http://127.0.0.1:{dash}"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        assert "SUCCEEDED" in r.stdout
        ev = read_events(tmp_path / "run")
        nodes = {e["node_id"] for e in ev if e["event"] == "started"}
        assert len(nodes) == 2, "blocks did not train on both nodes"
        r2 = subprocess.run(
            CLI + ["submit", str(cfg), "--address", f"http://127.0.0.1:{dash}", "--no-wait"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r2.returncode == 0 and r2.stdout.strip().startswith("raysubmit_")
    finally:
        _kill_started(temp)
        shutil.rmtree(temp, ignore_errors=True)
        cur = Path("/tmp/ray/ray_current_cluster")  # `ray start` records itself here; undo ours
        if cur.exists() and f":{port}" in cur.read_text():
            cur.unlink()
    time.sleep(1.0)
    assert not set(_ray_pids()) - before, "Ray processes of this test outlive it"
