"""One operator per run folder. `run`, `plan`, `train-block` and `eval` hold RUN_DIR/run.lock
(pid, host, command) while they work; a second command exits 2 naming the holder. A lock left
by a process that died (same host, pid gone) is taken over; one from another host is trusted
until its owner's heartbeat is older than `stale_after_s` (the holder touches it periodically)."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Optional

from .errors import InputError

LOCK_FILE = "run.lock"


class LockHeld(InputError):
    pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def read_lock(run_dir: Path) -> Optional[dict]:
    try:
        return json.loads((Path(run_dir) / LOCK_FILE).read_text())
    except (OSError, ValueError):
        return None


class RunLock:
    """Context manager; re-entrant in one process (a `run` calls the plan stage under its lock)."""

    _held: dict = {}

    def __init__(self, run_dir: Path, command: str, stale_after_s: float = 600.0, heartbeat_s: float = 60.0):
        self.run_dir, self.command = Path(run_dir), command
        self.path = self.run_dir / LOCK_FILE
        self.stale_after_s, self.heartbeat_s = stale_after_s, heartbeat_s
        self.took_over: Optional[dict] = None
        self._stop = threading.Event()
        self._nested = False

    def _stale(self, info: dict) -> bool:
        if info.get("host") == socket.gethostname():
            return not _alive(int(info.get("pid", -1)))
        try:
            age = time.time() - self.path.stat().st_mtime
        except OSError:
            return True
        return age > self.stale_after_s

    def acquire(self) -> "RunLock":
        key = str(self.path.resolve())
        if RunLock._held.get(key) == os.getpid():
            self._nested = True
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command, "since": time.time()}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                info = read_lock(self.run_dir)
                if info is None:  # being written, or garbage: give it a moment
                    time.sleep(0.2)
                    info = read_lock(self.run_dir) or {}
                if info and not self._stale(info):
                    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("since", 0)))
                    raise LockHeld(
                        f"{self.run_dir}: in use by `{info.get('command')}` (pid {info.get('pid')} on "
                        f"{info.get('host')}, since {since}); wait for it to end or stop it "
                        f"(if that process is gone, remove {self.path})"
                    ) from None
                # stale: move it away under a unique name, so only one taker wins the next O_EXCL
                aside = self.path.with_name(f".{LOCK_FILE}.{os.getpid()}.stale")
                try:
                    os.replace(self.path, aside)
                    aside.unlink(missing_ok=True)
                    self.took_over = info
                except FileNotFoundError:
                    pass
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            RunLock._held[key] = os.getpid()
            self._key = key
            threading.Thread(target=self._beat, daemon=True).start()
            return self
        raise LockHeld(f"{self.path}: could not take the run lock (another process keeps taking it)")

    def _beat(self):
        while not self._stop.wait(self.heartbeat_s):
            try:
                os.utime(self.path)
            except OSError:
                return

    def release(self) -> None:
        if self._nested:
            return
        self._stop.set()
        info = read_lock(self.run_dir)
        if info and info.get("pid") == os.getpid() and info.get("host") == socket.gethostname():
            self.path.unlink(missing_ok=True)
        RunLock._held.pop(getattr(self, "_key", ""), None)

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
