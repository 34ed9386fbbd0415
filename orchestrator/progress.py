"""Progress of the training blocks for people watching a run: a live table on a terminal, and
one plain line per block every `log_every_s` seconds when stdout is not one (a Ray job's log,
CI, nohup), so that a job log says what is happening."""

from __future__ import annotations

import sys
import time

from rich.console import Console
from rich.live import Live
from rich.table import Table


def _fmt(p: dict) -> dict:
    it, tot, ips = p.get("iteration"), p.get("total"), p.get("it_per_s")
    eta = f"{(tot - it) / ips:.0f} s" if ips and it is not None and tot and p["state"] == "running" else ""
    return {
        "state": p["state"],
        "iteration": f"{it}/{tot}" if it is not None else "",
        "PSNR": f"{p['psnr']:.2f}" if p.get("psnr") is not None else "",
        "Gaussians": str(p["gaussians"]) if p.get("gaussians") is not None else "",
        "it/s": f"{ips:.1f}" if ips and p["state"] == "running" else "",
        "ETA": eta,
    }


def plain_line(block_id: int, p: dict) -> str:
    f = _fmt(p)
    parts = [f"block {block_id}", f["state"]]
    parts += [f"it {f['iteration']}"] if f["iteration"] else []
    parts += [f"PSNR {f['PSNR']}"] if f["PSNR"] else []
    parts += [f"{f['Gaussians']} Gaussians"] if f["Gaussians"] else []
    parts += [f"{f['it/s']} it/s"] if f["it/s"] else []
    parts += [f"ETA {f['ETA']}"] if f["ETA"] else []
    loss = loss_parts(p)
    parts += [loss] if loss else []
    return "  ".join(parts)


def loss_parts(p: dict) -> str:
    """`loss 0.312 = l1 0.051 + flatten 0.102 + ...`: the total and each weighted term in it,
    largest first, so a term that runs away shows by name."""
    if p.get("loss") is None:
        return ""
    parts = sorted(((k[5:], v) for k, v in p.items() if k.startswith("part_")), key=lambda kv: -abs(kv[1]))
    return f"loss {p['loss']:.4g}" + (" = " + " + ".join(f"{k} {v:.3g}" for k, v in parts) if parts else "")


class LiveTable:
    def __init__(self, plan, run_dir, disabled: bool = False, log_every_s: float = 30.0, stream=None):
        self.plan, self.disabled, self.log_every_s = plan, disabled, log_every_s
        self.stream = stream or sys.stdout
        self.console = Console(stderr=True)
        self.plain = not disabled and not self.stream.isatty()
        self.live = (
            None
            if disabled or self.plain
            else Live(self._table({}), console=self.console, refresh_per_second=2, transient=False)
        )
        self.t0 = time.time()
        self._last_plain = -float("inf")
        self._prog: dict = {}

    def _table(self, prog: dict) -> Table:
        t = Table(title=f"training blocks ({time.time() - getattr(self, 't0', time.time()):.0f} s)")
        cols = ("state", "iteration", "PSNR", "Gaussians", "it/s", "ETA")
        t.add_column("block", justify="right")
        for c in cols:
            t.add_column(c, justify="right")
        for b in self.plan.blocks:
            f = _fmt(prog.get(b.id, {"state": "queued"}))
            t.add_row(str(b.id), *(f[c] for c in cols))
        return t

    def _print_plain(self, prog: dict):
        stamp = f"[{time.time() - self.t0:6.0f} s]"
        for b in self.plan.blocks:
            print(f"{stamp} {plain_line(b.id, prog.get(b.id, {'state': 'queued'}))}", file=self.stream, flush=True)

    def update(self, prog: dict):
        self._prog = prog
        if self.live:
            self.live.update(self._table(prog))
        elif self.plain and time.time() - self._last_plain >= self.log_every_s:
            self._last_plain = time.time()
            self._print_plain(prog)

    def __enter__(self):
        if self.live:
            self.live.__enter__()
        return self

    def __exit__(self, *a):
        if self.live:
            self.live.__exit__(*a)
        elif self.plain:
            self._print_plain(self._prog)  # the final state, whatever the interval
