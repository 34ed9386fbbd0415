"""One operator per run folder. `run`, `plan`, `train-block` and `eval` hold RUN_DIR/run.lock
while they work; a second command exits 2 naming the holder.

The lock is an OS lock (`flock`) on the lock file, which the kernel drops when its process ends,
plus a holder record in the file (pid, host, boot id, pid namespace, command). Taking it over can
therefore never make two holders: whoever holds the OS lock is the only one that may write the
record. The record covers what the OS lock cannot see: a holder on another machine whose file
system does not share locks is trusted until its heartbeat (the file's mtime, touched every
`heartbeat_s`) is older than `stale_after_s`. "Another machine" is judged by host name, boot id
and pid namespace together, so a container sharing the host's name is not mistaken for it."""

from __future__ import annotations

import fcntl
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


def _read(path: str) -> Optional[str]:
    try:
        return Path(path).read_text().strip() or None
    except OSError:
        return None


def machine() -> dict:
    """What tells this machine and pid namespace apart from another: the host name, the kernel's
    boot id and the pid namespace (a container has its own, even with the host's name)."""
    try:
        ns = os.readlink("/proc/self/ns/pid")
    except OSError:
        ns = None
    return {"host": socket.gethostname(), "boot_id": _read("/proc/sys/kernel/random/boot_id"), "pid_ns": ns}


def same_machine(info: dict) -> bool:
    """Whether a holder record was written on this machine, in this pid namespace (its pid then
    means what it says here). Records without a boot id or namespace are judged by host name."""
    me = machine()
    if info.get("host") != me["host"]:
        return False
    return all(info.get(k) in (None, me[k]) for k in ("boot_id", "pid_ns"))


def read_lock(run_dir: Path) -> Optional[dict]:
    try:
        return json.loads((Path(run_dir) / LOCK_FILE).read_text())
    except (OSError, ValueError):
        return None


def holder_alive(run_dir: Path, info: dict) -> bool:
    """Whether the holder of a lock record still works: on this machine, whether anyone holds the
    OS lock; from another machine, assumed so (its heartbeat decides a takeover)."""
    if not same_machine(info):
        return True
    try:
        fd = os.open(Path(run_dir) / LOCK_FILE, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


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
        self._fd: Optional[int] = None

    def _held_by(self, info: dict) -> LockHeld:
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("since", 0)))
        return LockHeld(
            f"{self.run_dir}: in use by `{info.get('command')}` (pid {info.get('pid')} on "
            f"{info.get('host')}, since {since}); wait for it to end or stop it "
            f"(if that process is gone, remove {self.path})"
        )

    def _open_locked(self) -> Optional[int]:
        """An fd of the lock file holding its OS lock, None when another process holds it. The
        file may be replaced between open and lock (a holder unlinks it on release): then the
        lock is on a file nobody else will see, so open it again."""
        for _ in range(20):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                return None
            try:
                if os.fstat(fd).st_ino == os.stat(self.path).st_ino:
                    return fd
            except FileNotFoundError:
                pass
            os.close(fd)
        raise LockHeld(f"{self.path}: could not take the run lock (another process keeps replacing it)")

    def _fresh_elsewhere(self, info: dict) -> bool:
        """A record from another machine whose heartbeat is recent: its holder may be alive where
        this machine's OS lock cannot see it."""
        if not info or same_machine(info):
            return False
        try:
            age = time.time() - self.path.stat().st_mtime
        except OSError:
            return False
        return age <= self.stale_after_s

    def acquire(self) -> "RunLock":
        key = str(self.path.resolve())
        if RunLock._held.get(key) == os.getpid():
            self._nested = True
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fd = self._open_locked()
        if fd is None:
            raise self._held_by(read_lock(self.run_dir) or {"command": "another command"})
        info = read_lock(self.run_dir)
        if info and self._fresh_elsewhere(info):
            os.close(fd)
            raise self._held_by(info)
        pause = float(os.environ.get("GIGA_LOCK_PAUSE_S", 0) or 0)  # tests: widen the race window
        if pause:
            time.sleep(pause)
        self.took_over = info or None
        me = {**machine(), "pid": os.getpid(), "command": self.command, "since": time.time()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(me).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        RunLock._held[key] = os.getpid()
        self._key = key
        threading.Thread(target=self._beat, daemon=True).start()
        return self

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
        if self._fd is not None:
            # unlinked while still locked: a waiting opener finds the inode gone and opens anew
            try:
                if os.fstat(self._fd).st_ino == os.stat(self.path).st_ino:
                    self.path.unlink()
            except FileNotFoundError:
                pass
            os.close(self._fd)
            self._fd = None
        RunLock._held.pop(getattr(self, "_key", ""), None)

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
