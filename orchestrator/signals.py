"""Clean stops. SIGTERM (`ray job stop`, a pod eviction, `kill`) and SIGINT (Ctrl-C) raise
`Interrupted` in the driver's main thread, so `finally` blocks run, temp files are removed and
the journal says "interrupted". Block actors cannot be interrupted mid-call, so the driver asks
them through a file in the run folder (`stop.request`), which the trainer polls between
iterations: each block checkpoints where it is and returns."""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

STOP_FILE = "stop.request"
NAMES = {signal.SIGTERM: "SIGTERM", signal.SIGINT: "SIGINT"}


class Interrupted(BaseException):
    """A stop signal. A BaseException (like KeyboardInterrupt), so `except Exception` in a stage
    never swallows it. `exit_code` is the shell's 128 + signal number (143, 130)."""

    def __init__(self, signum: int):
        self.signum = signum
        self.exit_code = 128 + int(signum)
        super().__init__(NAMES.get(signum, f"signal {signum}"))


@contextmanager
def stop_signals() -> Iterator[None]:
    """While inside, SIGTERM and SIGINT raise Interrupted (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)
    old = {s: signal.signal(s, handler) for s in NAMES}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def request_stop(run_dir: Path, reason: str) -> Path:
    p = Path(run_dir) / STOP_FILE
    p.write_text(json.dumps({"reason": reason, "time": time.time(), "pid": os.getpid()}))
    return p


def clear_stop(run_dir: Path) -> None:
    (Path(run_dir) / STOP_FILE).unlink(missing_ok=True)


def stop_poller(run_dir: Path, every_s: float = 0.5) -> Callable[[], bool]:
    """A cheap `should_stop` for the training loop: looks for the stop file at most every `every_s`."""
    p = Path(run_dir) / STOP_FILE
    last = [0.0, False]

    def should_stop() -> bool:
        now = time.monotonic()
        if now - last[0] >= every_s:
            last[0], last[1] = now, p.exists()
        return last[1]
    return should_stop


@contextmanager
def signal_flag() -> Iterator[dict]:
    """While inside, the first SIGTERM / SIGINT only sets flag["sig"] (a loop that polls it stops
    at a clean point); a second one raises Interrupted."""
    flag: dict = {"sig": None}
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        if flag["sig"] is not None:
            raise Interrupted(signum)
        flag["sig"] = signum
    old = {s: signal.signal(s, handler) for s in NAMES}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)
