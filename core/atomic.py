"""Atomic writes: every artifact is written to a temp file beside it, then renamed into place,
so a killed process never leaves a half-written output and a failed stage never clobbers a
good one."""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

TMP_SUFFIX = ".tmp"


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's (or a folder's) data to the disk: a rename after it cannot expose a file
    whose blocks were never written (the classic zero-length file after a power cut)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


# temp files are made private (0600, 0700); what is renamed into place gets the permissions a
# plain open() would give it, so outputs are readable by whoever the user's umask lets read them
_UMASK = _umask()


@contextmanager
def atomic_path(path: str | os.PathLike, durable: bool = True, keep_previous: str | None = None) -> Iterator[Path]:
    """Yield a temp path in the same folder; rename it onto `path` only if the block succeeds.
    `durable`: fsync the file before and the folder after the rename. `keep_previous`: the
    file it replaces is renamed to this name first (a checkpoint keeps its predecessor)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    os.fchmod(fd, 0o666 & ~_UMASK)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if durable:
            fsync_path(tmp_path)
        if keep_previous is not None and path.exists():
            os.replace(path, path.with_name(keep_previous))
        os.replace(tmp_path, path)
        if durable:
            fsync_path(path.parent)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(path: str | os.PathLike, data, durable: bool = True, keep_previous: str | None = None) -> None:
    """Write `data` (a bytes-like object, or a list of them written one after the other: no
    joined copy) atomically with plain os.write calls (a full disk raises OSError here, and the
    file it would replace is untouched)."""
    parts = data if isinstance(data, (list, tuple)) else [data]
    with atomic_path(path, durable, keep_previous) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC)
        try:
            for part in parts:
                write_all(fd, part)
        finally:
            os.close(fd)


def write_all(fd: int, data) -> None:
    """All of `data` (bytes-like) to `fd` with plain os.write calls: a full disk raises OSError at
    once, never a short file."""
    view = memoryview(data).cast("B")
    while view:
        view = view[os.write(fd, view[: 1 << 30]) :]


# what this module's writes leave when cut short: `.NAME.XXXXXXXX.tmp` (tempfile's 8 random
# characters) and `.NAME.old` of a folder swap
_TEMP = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")
# the folders of a run that the project writes, relative to the run folder (`*`: any block id)
RUN_FOLDERS = ("", "plan", "plan/blocks", "blocks", "blocks/*", "merged", "merged.tiles", "eval", "rerun")
SWAPPED = ("plan", "merged", "eval")  # folders replaced whole by `atomic_dir`


def is_temp_name(name: str) -> bool:
    """Whether `name` is one this module makes for a write in progress."""
    return bool(_TEMP.match(name))


def sweep_temp(root: str | os.PathLike, folders=RUN_FOLDERS) -> list[Path]:
    """Remove what interrupted atomic writes left in the run folder `root`: `.NAME.XXXXXXXX.tmp`
    files and folders, and `.plan.old` / `.merged.old` / `.eval.old` of a swap, only in the
    folders the project writes there (`folders`, never deeper). Nothing else is touched. Only
    safe while nothing else writes there (the run lock)."""
    root = Path(root)
    removed = []
    for pattern in folders:
        for d in sorted(root.glob(pattern)) if pattern else [root]:
            if not d.is_dir() or d.is_symlink():
                continue
            for e in sorted(d.iterdir()):
                old = d == root and e.name in {f".{n}.old" for n in SWAPPED}
                if not (is_temp_name(e.name) or old):
                    continue
                if e.is_dir() and not e.is_symlink():
                    shutil.rmtree(e, ignore_errors=True)
                else:
                    e.unlink(missing_ok=True)
                removed.append(e)
    return removed


def write_text(path: str | os.PathLike, text: str, durable: bool = True) -> None:
    write_bytes(path, text.encode(), durable)


def write_json(path: str | os.PathLike, obj, durable: bool = True) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n", durable)


@contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Build a whole folder under a temp name, then swap it in (the old one is removed only
    after the new one is complete)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_UMASK)
    try:
        yield tmp
        for dirpath, _, filenames in os.walk(tmp):  # durable before it becomes visible
            for n in filenames:
                fsync_path(Path(dirpath) / n)
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
        os.replace(tmp, path)
        fsync_path(path.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
