"""The run lock and the run folder: one holder however takers race, a holder identity that
survives containers, and nothing outside a run folder touched."""

import json
import os
import socket
import subprocess
import sys
import time

import browser
import pytest
from conftest import ROOT, write_config
from typer.testing import CliRunner

from orchestrator.cli import app

TAKER = r"""
import sys, time
from core.lock import LockHeld, RunLock
t0 = time.time()
try:
    with RunLock(sys.argv[1], "run"):
        a = time.time()
        time.sleep(0.3)
        print("held", a, time.time(), flush=True)
except LockHeld:
    print("refused", flush=True)
"""


def _stale_record(run_dir):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that is gone
    rec = {"pid": dead.pid, "host": socket.gethostname(), "command": "run", "since": time.time() - 5}
    (run_dir / "run.lock").write_text(json.dumps(rec))


def test_racing_takers_of_a_stale_lock_never_both_hold_it(tmp_path):
    """Two processes take over a stale lock at once, one pausing 0.4 s after its check (where the
    old rename-based takeover let the second one in and then threw its live lock away): in every
    round one holds the lock and the other is refused, and no two hold intervals overlap."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    held, refused = [], 0
    for _ in range(6):
        _stale_record(run_dir)
        slow = subprocess.Popen(
            [sys.executable, "-c", TAKER, str(run_dir)],
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "GIGA_LOCK_PAUSE_S": "0.4"},
        )
        time.sleep(0.15)
        fast = subprocess.Popen([sys.executable, "-c", TAKER, str(run_dir)], stdout=subprocess.PIPE, text=True)
        for p in (slow, fast):
            out = p.communicate(timeout=30)[0].split()
            if out[0] == "held":
                held.append((float(out[1]), float(out[2])))
            else:
                refused += 1
    held.sort()
    assert len(held) >= 6 and refused >= 1
    assert all(b[0] >= a[1] for a, b in zip(held, held[1:])), held  # never two holders at once
    assert not (run_dir / "run.lock").exists()


def test_a_record_from_another_pid_namespace_is_not_judged_by_its_pid(tmp_path):
    """A container with the host's name (`ray up` with --net=host) has its own pid namespace: its
    record is trusted while its heartbeat is fresh, not taken over because that pid is not ours."""
    from core.lock import LockHeld, RunLock, machine, same_machine

    me = machine()
    assert same_machine(me) and me["host"] == socket.gethostname()
    rec = {**me, "pid_ns": "pid:[4026531999]", "pid": 999999, "command": "run", "since": time.time()}
    (tmp_path / "run.lock").write_text(json.dumps(rec))
    assert not same_machine(rec)
    try:
        RunLock(tmp_path, "eval").acquire()
        raise AssertionError("took a fresh lock of another pid namespace")
    except LockHeld as e:
        assert "pid 999999" in str(e)
    old = time.time() - 3600  # its heartbeat stopped an hour ago: taken over
    os.utime(tmp_path / "run.lock", (old, old))
    with RunLock(tmp_path, "eval") as lk:
        assert lk.took_over["pid"] == 999999


def test_run_refuses_a_folder_that_is_not_a_run_and_touches_nothing(tiny_scene, tmp_path):
    """`run --out` naming a home folder with its own dot-files and temp files: exit 2, one line,
    and every file there as it was."""
    home = tmp_path / "home"
    (home / ".config.old").mkdir(parents=True)
    (home / ".config.old" / "settings").write_text("keep")
    (home / "docs").mkdir()
    (home / "docs" / ".report.docx.tmp").write_text("keep")
    (home / "proj" / ".git").mkdir(parents=True)
    (home / "proj" / ".git" / ".index.tmp").write_text("keep")
    before = sorted((p.relative_to(home), p.read_bytes() if p.is_file() else None) for p in home.rglob("*"))
    cfg = write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "unused")
    for cmd in (["run", str(cfg), "--out", str(home), "-q"], ["plan", str(cfg), "--out", str(home)]):
        r = CliRunner().invoke(app, cmd)
        assert r.exit_code == 2, r.output
        assert "not a giga-orchestrate run folder" in r.output and len(r.output.strip().splitlines()) == 1
        assert "Traceback" not in r.output
    after = sorted((p.relative_to(home), p.read_bytes() if p.is_file() else None) for p in home.rglob("*"))
    assert after == before


def test_the_sweep_removes_only_the_projects_temp_names_in_its_folders(tmp_path):
    from core.atomic import sweep_temp, write_text

    run = tmp_path / "run"
    mine = [run / ".merged.ab12cd34.tmp", run / "blocks" / "0" / ".ckpt.pt.k3j9x0qa.tmp", run / ".eval.old"]
    theirs = [
        run / "notes" / ".draft.ab12cd34.tmp",  # a folder the project does not write
        run / ".report.docx.tmp",  # not a name the project makes
        run / "blocks" / "0" / "deep" / ".x.ab12cd34.tmp",  # deeper than the project writes
        run / ".config.old",  # a swap folder the project never makes
    ]
    for p in mine + theirs:
        write_text(p, "x", durable=False)
    removed = sweep_temp(run)
    assert sorted(removed) == sorted(mine)
    assert all(p.exists() for p in theirs) and not any(p.exists() for p in mine)


def test_the_viewer_prints_the_url_that_opens_the_run_and_takes_a_free_port(tmp_path, capsys, monkeypatch):
    """With the default gRPC port taken, `serve` takes another, waits until both servers answer,
    and prints the address with `?url=` naming its relay (the bare address opens rerun's welcome
    page); a rerun that exits at once is one error, not a URL that leads nowhere."""
    import socket as so
    from urllib.parse import parse_qs, urlparse
    from urllib.request import urlopen

    import pytest

    from orchestrator import viewer

    rrd = tmp_path / "run.rrd"
    import rerun as rr

    rec = rr.RecordingStream("giga-test")
    rec.save(str(rrd))
    rec.log("x", rr.Points3D([[0, 0, 0]]))
    rec.flush()
    rec.disconnect()
    taken = so.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    busy = taken.getsockname()[1]
    p, writer = viewer.serve(rrd, grpc_port=busy, web_port=viewer.free_port(9090))
    try:
        url = capsys.readouterr().out.strip().split("open ", 1)[1]
        u = urlparse(url)
        relay = parse_qs(u.query)["url"][0]
        assert relay.startswith("rerun+http://127.0.0.1:") and relay.endswith("/relay") and f":{busy}/" not in relay
        assert relay == writer
        with urlopen(f"http://127.0.0.1:{u.port}/", timeout=5) as r:
            assert r.status == 200
    finally:
        viewer.stop(p)
        taken.close()
    monkeypatch.setattr(viewer, "rerun_bin", lambda: "false")
    with pytest.raises(viewer.ViewerError, match="exited"):
        viewer.serve(rrd, timeout_s=5)


@pytest.mark.slow
@pytest.mark.skipif(not browser.available(), reason="no chromium (scripts/setup.sh installs it as root)")
def test_the_printed_url_opens_the_recording_in_a_browser(tmp_path, capsys):
    """Headless Chromium at the address `serve` prints shows the recording (a magenta image we
    logged), not rerun's welcome page. The last screenshot stays in the test's folder."""
    import cv2
    import numpy as np
    import rerun as rr

    from orchestrator import viewer

    rrd = tmp_path / "run.rrd"
    rec = rr.RecordingStream("giga-browser-test")
    rec.save(str(rrd))
    img = np.zeros((64, 64, 3), np.uint8)
    img[..., 0] = img[..., 2] = 255
    rec.log("magenta", rr.Image(img))
    rec.flush()
    rec.disconnect()  # the file complete, as a finished run leaves run.rrd
    p, _ = viewer.serve(rrd, grpc_port=viewer.free_port(9876), web_port=viewer.free_port(9090))
    try:
        url = capsys.readouterr().out.strip().split("open ", 1)[1]
        with browser.Browser() as b:
            shot = b.wait_for(b.open(url), lambda im: _magenta(im) > 0.02)
    finally:
        viewer.stop(p)
    cv2.imwrite(str(tmp_path / "viewer.png"), shot)
    assert _magenta(shot) > 0.02, f"the recording did not show: {tmp_path / 'viewer.png'}"


def _magenta(px) -> float:
    px = px.astype(int)
    return float(((px[..., 2] > 200) & (px[..., 0] > 200) & (px[..., 1] < 80)).mean())


def test_atomic_outputs_get_the_umasks_permissions_not_the_temp_files(tmp_path):
    """A file or folder written atomically is readable as a plain open() would make it (a GIS
    server or a colleague reads the outputs), not private like the temp name it was built under."""
    import stat

    code = (
        "import os, sys; os.umask(0o022); from core.atomic import atomic_dir, write_json; "
        "write_json(sys.argv[1] + '/a.json', {}); "
        "d = atomic_dir(sys.argv[1] + '/d'); t = d.__enter__(); (t / 'x').write_text('1'); d.__exit__(None, None, None)"
    )
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True, cwd=ROOT)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o755
