"""`status`: fold every journal event of a run into a table of blocks and stages."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .journal import read_events

BLOCK_FIELDS = ("iteration", "total", "psnr", "host", "device", "started", "finished", "error", "resumed_from")


def _block_event(s: dict, k: str, e: dict) -> None:
    """One journal event of a block folded into its row."""
    if k in ("started", "retried"):
        s.update(
            state="running",
            attempts=s["attempts"] + 1,
            host=e.get("host"),
            device=e.get("device"),
            resumed_from=e.get("resumed_from"),
        )
        s["started"] = s["started"] or e["time"]
    elif k == "progress":
        s.update(iteration=e.get("iteration"), total=e.get("total"), psnr=e.get("psnr"))
        if s["state"] == "queued":
            s["state"] = "running"
        s.setdefault("_beats", []).append(e["time"])
    elif k == "done":
        s.update(state="done", finished=e["time"], psnr=e.get("test_psnr", s["psnr"]), error=None)
    elif k == "failed":
        s.update(state="failed", error=e.get("error"))
    elif k == "interrupted":
        s.update(state="interrupted", iteration=e.get("iteration", s["iteration"]))
    elif k == "queued":
        s["state"] = "queued"
    elif k == "resumed":
        s["resumed_from"] = e.get("iteration")
    elif k == "skipped":
        s.update(state="done")
    s["last_seen"] = e["time"]


STAGE_STATES = {
    "stage_started": "running",
    "run_started": "running",
    "run_failed": "failed",
    "interrupted": "interrupted",
}


def _stage_event(stages: dict, st: str, k: str, e: dict) -> None:
    """One journal event of a stage (no block) folded into its row."""
    g = stages.setdefault(st, {"stage": st, "state": "pending", "seconds": None})
    if k in ("stage_done", "run_done"):
        g.update(state="done", seconds=e.get("seconds"))
    elif k in STAGE_STATES:
        g["state"] = STAGE_STATES[k]


def _fold(ev: list) -> tuple[dict, dict]:
    blocks: dict = {}
    stages: dict = {}
    for e in ev:
        b, k = e.get("block"), e["event"]
        if k == "run_started":  # a new run: the stages of the previous one are history
            for g in stages.values():
                g.update(state="pending", seconds=None)
        if b is not None:
            row = {"block": int(b), "state": "queued", "attempts": 0, **dict.fromkeys(BLOCK_FIELDS)}
            _block_event(blocks.setdefault(int(b), row), k, e)
        elif e.get("stage"):
            _stage_event(stages, e["stage"], k, e)
    return blocks, stages


def _mark_stale(blocks: dict) -> None:
    """Seconds per block, and `stale` for a running one with no heartbeat for a few log
    intervals (a killed node, a driver gone without a word)."""
    now = time.time()
    for s in blocks.values():
        if s["started"] and s["finished"]:
            s["seconds"] = s["finished"] - s["started"]
        beats = s.pop("_beats", [])
        gaps = np.diff(beats) if len(beats) > 1 else []
        s["stale_after_s"] = max(5 * float(np.median(gaps)), 120.0) if len(gaps) else 900.0
        s["heartbeat_age_s"] = now - s["last_seen"] if s.get("last_seen") else None
        if s["state"] == "running" and s["heartbeat_age_s"] is not None and s["heartbeat_age_s"] > s["stale_after_s"]:
            s["state"] = "stale"


def _holder(run_dir: Path) -> dict | None:
    """The run lock's record, with whether its holder still works (as far as this machine can tell)."""
    from core.lock import holder_alive, read_lock

    lock = read_lock(run_dir)
    if not lock:
        return None
    return {**lock, "alive": holder_alive(run_dir, lock)}


def _saved_config(cfg_p: Path) -> dict | None:
    import yaml

    if not cfg_p.is_file():
        return None
    try:
        return yaml.safe_load(cfg_p.read_text())
    except yaml.YAMLError:
        return None


def summarize(run_dir: Path) -> dict:
    """Blocks and stages of a run from its journals, the lock's holder and the saved config."""
    ev = read_events(run_dir)
    blocks, stages = _fold(ev)
    _mark_stale(blocks)
    holder = _holder(run_dir)
    live = bool(holder and holder["alive"])
    for g in list(stages.values()) + list(blocks.values()):  # "running" with no live operator: cut off
        if g["state"] == "running" and not live:
            g["state"] = "stopped"
    cfg_p = Path(run_dir) / "config.yaml"
    return {
        "run_dir": str(run_dir),
        "events": len(ev),
        "lock": holder,
        "blocks": [blocks[k] for k in sorted(blocks)],
        "stages": list(stages.values()),
        "config_file": str(cfg_p) if cfg_p.is_file() else None,
        "config": _saved_config(cfg_p),
    }


def render_table(s: dict):
    from rich.console import Console
    from rich.table import Table

    c = Console()
    t = Table(title=f"blocks of {s['run_dir']}")
    for col in ("block", "state", "attempts", "iteration", "PSNR", "host", "device", "error"):
        t.add_column(col)
    for b in s["blocks"]:
        it = f"{b['iteration']}/{b['total']}" if b["iteration"] is not None else ""
        t.add_row(
            str(b["block"]),
            b["state"],
            str(b["attempts"]),
            it,
            f"{b['psnr']:.2f}" if b["psnr"] else "",
            b["host"] or "",
            b["device"] or "",
            (b["error"] or "")[:60],
        )
    c.print(t)
    t2 = Table(title="stages")
    for col in ("stage", "state", "seconds"):
        t2.add_column(col)
    for g in s["stages"]:
        t2.add_row(g["stage"], g["state"], f"{g['seconds']:.1f}" if g["seconds"] else "")
    c.print(t2)
    if s.get("lock"):
        lk = s["lock"]
        c.print(
            f"held by `{lk.get('command')}` (pid {lk.get('pid')} on {lk.get('host')})"
            + ("" if lk["alive"] else " [red]- that process is gone (stale lock)[/red]")
        )
    if s.get("config"):
        import yaml

        c.print(f"[bold]config[/bold] ({s['config_file']}):")
        c.print(yaml.safe_dump(s["config"], sort_keys=False).rstrip(), markup=False, highlight=False)
