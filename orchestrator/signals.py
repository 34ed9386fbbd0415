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

    _state["pending"].clear()
    old = {s: signal.signal(s, _raise) for s in NAMES}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


# Raising from a handler while Ray's Cython code runs corrupts the call (a SystemError), so the
# scheduler defers: inside `deferred()` a signal is only recorded and the loop raises it itself.
_state: dict = {"defer": 0, "pending": []}


def _raise(signum, frame):
    if _state["defer"]:
        _state["pending"].append(signum)
        return
    raise Interrupted(signum)


@contextmanager
def deferred() -> Iterator[None]:
    _state["defer"] += 1
    try:
        yield
    finally:
        _state["defer"] -= 1


def pending() -> list[int]:
    """Signals received inside `deferred()` and not yet acted on."""
    return list(_state["pending"])


def raise_pending() -> None:
    if _state["pending"]:
        raise Interrupted(_state["pending"][0])


def retake_signals() -> None:
    """Install the handlers again: `ray.init` replaces SIGTERM's with its own (which aborts)."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is not _raise:
        for s in NAMES:
            signal.signal(s, _raise)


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
