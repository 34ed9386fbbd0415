"""Live and offline viewing with the rerun CLI, always bound to 127.0.0.1 (the Python API's
servers bind every interface)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from pathlib import Path
from urllib.parse import quote
from urllib.request import urlopen

from core.errors import StageError

from .dashboard import rerun_bin

GRPC_PORT = 9876
WEB_PORT = 9090


class ViewerError(StageError):
    pass


def free_port(preferred: int) -> int:
    """`preferred` when nothing listens there on 127.0.0.1, else a free port the kernel picks."""
    for port in (preferred, 0):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise ViewerError("no free TCP port on 127.0.0.1 for the rerun viewer")


def viewer_url(web_port: int, grpc_port: int) -> str:
    """The address that opens the recording (rerun's bare web address shows its welcome page)."""
    return f"http://127.0.0.1:{web_port}/?url=" + quote(f"rerun+http://127.0.0.1:{grpc_port}/relay", safe="")


def _up(p: subprocess.Popen, web_port: int, grpc_port: int, timeout_s: float) -> None:
    """Wait until both servers answer; a rerun that exits or stays silent is an error."""
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        if p.poll() is not None:
            raise ViewerError(f"the rerun viewer exited ({p.returncode}) before it served; see its log above")
        try:
            with (
                socket.create_connection(("127.0.0.1", grpc_port), 0.5),
                urlopen(f"http://127.0.0.1:{web_port}/", timeout=1) as r,
            ):
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.2)
    stop(p)
    raise ViewerError(f"the rerun viewer did not answer on 127.0.0.1:{web_port} within {timeout_s:.0f} s")


def serve(rrd: Path | None, grpc_port: int = GRPC_PORT, web_port: int = WEB_PORT, timeout_s: float = 30.0):
    """Start `rerun --serve-web --bind 127.0.0.1` on free ports (the defaults when free) and wait
    until it answers; returns (process, gRPC URL for the writers). Prints the URL that opens the
    recording."""
    grpc_port = free_port(grpc_port)
    web_port = free_port(web_port if web_port != grpc_port else 0)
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
    p = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL)
    _up(p, web_port, grpc_port, timeout_s)
    print(f"rerun web viewer: open {viewer_url(web_port, grpc_port)}", flush=True)
    return p, f"rerun+http://127.0.0.1:{grpc_port}/relay"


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
