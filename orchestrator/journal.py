"""The run journal: MCAP files of JSON events (with a JSON schema), unchunked and flushed after
every event, so a killed process loses at most the event it was writing. Each process writes a
file of its own and never appends to an old one (a crashed file may be truncated); readers take
every journal file of a run and stream what is complete."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Iterator

from mcap.writer import Writer

SCHEMA = {
    "type": "object",
    "properties": {
        "event": {"type": "string"},
        "stage": {"type": "string"},
        "block": {"type": ["integer", "null"]},
        "time": {"type": "number"},
        "node": {"type": "string"},
        "pid": {"type": "integer"},
    },
    "required": ["event", "time"],
    "additionalProperties": True,
}


class Journal:
    """Append-only event log for one process. Thread-safe."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "xb")  # never reuse a file: a crash may have truncated it
        self._w = Writer(self._f, use_chunking=False, use_summary_offsets=False)
        self._w.start(profile="", library="giga-orchestrate")
        sid = self._w.register_schema("giga.Event", "jsonschema", json.dumps(SCHEMA).encode())
        self._ch = self._w.register_channel("/events", "json", sid)
        self._f.flush()
        self._lock = threading.Lock()
        self._seq = 0
        self.node = socket.gethostname()

    @classmethod
    def open_new(cls, folder: Path, prefix: str = "journal") -> "Journal":
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        p = folder / f"{prefix}.mcap"
        k = 0
        while True:
            try:
                return cls(p)
            except FileExistsError:
                k += 1
                p = folder / f"{prefix}-{k}.mcap"

    def log(self, event: str, **fields) -> dict:
        now = time.time()
        msg = {"event": event, "time": now, "node": self.node, "pid": os.getpid(), **fields}
        data = json.dumps(msg, default=str).encode()
        with self._lock:
            t = time.time_ns()
            self._w.add_message(self._ch, log_time=t, data=data, publish_time=t, sequence=self._seq)
            self._seq += 1
            self._f.flush()
        return msg

    def close(self):
        with self._lock:
            if not self._f.closed:
                self._w.finish()
                self._f.close()


def journal_files(run_dir: Path) -> list[Path]:
    run_dir = Path(run_dir)
    return sorted(p for p in run_dir.rglob("journal*.mcap") if p.is_file())


def read_file(path: Path) -> Iterator[dict]:
    """Every complete event of one journal file, truncated files included."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    with open(path, "rb") as f:
        try:
            for _, _, msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                try:
                    yield json.loads(msg.data)
                except ValueError:
                    continue
        except (McapError, EOFError, Exception) as e:  # a truncated tail ends the stream
            if isinstance(e, (KeyboardInterrupt, SystemExit)):
                raise
            return


def read_events(run_dir: Path) -> list[dict]:
    ev = [e for p in journal_files(run_dir) for e in read_file(p)]
    return sorted(ev, key=lambda e: e.get("time", 0))
