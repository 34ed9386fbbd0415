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
    cmd = [rerun_bin(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
           "--web-viewer-port", str(web_port)]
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
    p.wait(timeout=10)


def view_recording(rrd: Path, web: bool = True):
    if web:
        p, _ = serve(rrd)
        try:
            p.wait()
        except KeyboardInterrupt:
            stop(p)
    else:
        subprocess.run([rerun_bin(), str(rrd)])
