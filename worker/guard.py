"""Divergence guards for one block's training, read at log points (the loop's only host
read-back, so they cost nothing in between): a non-finite loss or parameter, the loss above a
multiple of its running minimum for several logs in a row, or the training PSNR's running median
far below its best. A trip names the guard and the numbers; the trainer then restores a state
from before the trouble began and goes on with lower learning rates."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import median
from typing import Optional

from core.errors import StageError


@dataclass
class Trip:
    iteration: int
    guard: str  # "non-finite", "loss" or "psnr"
    detail: str  # the numbers, for the journal and the one-line failure
    since: int  # the first log of the trouble: a good state is older than this


class Guard:
    """Watches (loss, training PSNR) at each log point. `ratio`: the loss may not stay above
    this many times its running minimum; `psnr_drop`: the median PSNR of the last `window` logs
    may not stay this many dB below its best; `patience`: logs in a row before either trips."""

    def __init__(self, ratio: float, psnr_drop: float, patience: int, window: int = 5):
        self.ratio, self.psnr_drop, self.patience = ratio, psnr_drop, patience
        self.min_loss = math.inf
        self.best_median = -math.inf
        self.psnrs: deque = deque(maxlen=window)
        self.psnr_its: deque = deque(maxlen=window)
        self.low_since = 0
        self.high: list[int] = []  # iterations of the current streak of high losses
        self.low: list[int] = []  # iterations of the current streak of low PSNR medians

    def check(self, it: int, loss: float, psnr: float, params_finite: bool = True) -> Optional[Trip]:
        if not (math.isfinite(loss) and params_finite):
            what = f"loss {loss}" if not math.isfinite(loss) else "a model parameter is NaN or infinite"
            return Trip(it, "non-finite", what, min(self.high + ([self.low_since] if self.low else []) + [it]))
        self.high = self.high + [it] if loss > self.ratio * self.min_loss else []
        if len(self.high) >= self.patience:
            return Trip(
                it,
                "loss",
                f"loss {loss:.4g} above {self.ratio:g} x its running minimum {self.min_loss:.4g} "
                f"for {len(self.high)} logs in a row",
                self.high[0],
            )
        if not self.high:
            self.min_loss = min(self.min_loss, loss)
        if math.isfinite(psnr):
            self.psnrs.append(psnr)
            self.psnr_its.append(it)
        if len(self.psnrs) == self.psnrs.maxlen:
            m = median(self.psnrs)
            if m < self.best_median - self.psnr_drop:
                self.low_since = self.low_since if self.low else self.psnr_its[0]
                self.low = self.low + [it]
            else:
                self.low = []
            if not self.low:
                self.best_median = max(self.best_median, m)
            if len(self.low) >= self.patience:
                return Trip(
                    it,
                    "psnr",
                    f"training PSNR {m:.2f} dB (median of {len(self.psnrs)} logs), {self.best_median - m:.1f} dB "
                    f"below its best {self.best_median:.2f} for {len(self.low)} logs in a row",
                    self.low_since,
                )
        return None

    @property
    def healthy(self) -> bool:
        """No streak is running: a state taken now is a good one to come back to."""
        return not self.high and not self.low

    def restart(self) -> None:
        """After a restore: the streaks and the PSNR window start again; the minima stand."""
        self.high, self.low = [], []
        self.psnrs.clear()
        self.psnr_its.clear()

    def rebase(self) -> None:
        """Where training changes what it scores (the random background starts: a pixel left
        partly transparent now shows a random colour, so loss and PSNR step down): the minima
        start again too, else that step reads as a divergence."""
        self.restart()
        self.min_loss, self.best_median = math.inf, -math.inf


class BlockDiverged(StageError):
    """A block that kept diverging after its recoveries: one line naming it, the guard and the numbers."""
