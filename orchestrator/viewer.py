"""Live and offline viewing with the rerun CLI, always bound to 127.0.0.1 (the Python API's
servers bind every interface)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

from .dashboard import rerun_bin

GRPC_PORT = 9876
WEB_PORT = 9090


def serve(rrd: Path | None, grpc_port: int = GRPC_PORT, web_port: int = WEB_PORT):
    """Start `rerun --serve-web --bind 127.0.0.1`; returns (process, gRPC URL for the writers)."""
    cmd = [
        rerun_bin(),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--port",
        str(grpc_port),
        "--web-viewer-port",
        str(web_port),
    ]
    if rrd is not None:
        cmd.append(str(rrd))
    p = subprocess.Popen(cmd, start_new_session=True)
    time.sleep(1.0)
    print(f"rerun web viewer: http://127.0.0.1:{web_port}  (gRPC rerun+http://127.0.0.1:{grpc_port}/proxy)")
    return p, f"rerun+http://127.0.0.1:{grpc_port}/proxy"


def stop(p: subprocess.Popen):
    """The `rerun` script spawns the real binary: stop the whole process group with SIGTERM."""
    try:
        os.killpg(p.pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    try:
        p.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()


class _Stopped(Exception):
    pass


def _raise(signum, frame):
    raise _Stopped(signum)


def wait_then_stop(p: subprocess.Popen) -> None:
    """Wait for the server; on Ctrl-C, SIGTERM, SIGHUP or any error stop its whole process group
    (it runs in a session of its own, so nothing else would)."""
    # SIGINT too: a process started in the background by a shell inherits SIGINT ignored, and
    # Python then never raises KeyboardInterrupt
    old = {s: signal.signal(s, _raise) for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    try:
        p.wait()
    except (KeyboardInterrupt, _Stopped):
        pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if p.poll() is None or _group_alive(p.pid):
            stop(p)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except (ProcessLookupError, PermissionError):
        return False


def view_recording(rrd: Path, web: bool = True):
    if web:
        p, _ = serve(rrd)
        wait_then_stop(p)
    else:
        subprocess.run([rerun_bin(), str(rrd)])
