"""A live terminal table of blocks (state, iteration, PSNR, speed, ETA) for people watching a run."""
from __future__ import annotations

import time

from rich.console import Console
from rich.live import Live
from rich.table import Table


class LiveTable:
    def __init__(self, plan, run_dir, disabled: bool = False):
        self.plan, self.disabled = plan, disabled
        self.console = Console(stderr=True)
        self.live = None if disabled else Live(self._table({}), console=self.console, refresh_per_second=2,
                                               transient=False)
        self.t0 = time.time()

    def _table(self, prog: dict) -> Table:
        t = Table(title=f"training blocks ({time.time() - getattr(self, 't0', time.time()):.0f} s)")
        for c in ("block", "state", "iteration", "PSNR", "Gaussians", "it/s", "ETA"):
            t.add_column(c, justify="right")
        for b in self.plan.blocks:
            p = prog.get(b.id, {"state": "queued"})
            it, tot = p.get("iteration"), p.get("total")
            ips = p.get("it_per_s")
            eta = f"{(tot - it) / ips:.0f} s" if ips and it is not None and tot and p["state"] == "running" else ""
            t.add_row(str(b.id), p["state"], f"{it}/{tot}" if it is not None else "",
                      f"{p['psnr']:.2f}" if p.get("psnr") else "", str(p.get("gaussians", "")),
                      f"{ips:.1f}" if ips else "", eta)
        return t

    def update(self, prog: dict):
        if self.live:
            self.live.update(self._table(prog))

    def __enter__(self):
        if self.live:
            self.live.__enter__()
        return self

    def __exit__(self, *a):
        if self.live:
            self.live.__exit__(*a)
