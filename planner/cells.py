"""Equal-camera cells on the aligned ground plane (VastGaussian): sort by the first ground axis
into m groups, each by the second into n. Cells do not overlap; outer ones are open (None)."""

from __future__ import annotations

import logging

import numpy as np

from core.errors import InputError

log = logging.getLogger(__name__)


class PartitionError(InputError):
    pass


def split_cells(xy: np.ndarray, m: int, n: int):
    """-> (cells, label): cells is a list of ((xmin, ymin), (xmax, ymax)) with None for +-inf,
    label[i] the cell of camera i. Near-collinear layouts are reduced to a single row of m*n."""
    N = len(xy)
    if m * n > N:
        raise PartitionError(f"partition.cells {m}x{n} asks for {m * n} cells but the scene has {N} cameras")
    spread = xy.max(0) - xy.min(0)
    if n > 1 and spread[1] < 0.01 * max(spread[0], 1e-12):
        log.warning("cameras lie on a line along the first ground axis: using %dx1 cells instead of %dx%d", m * n, m, n)
        m, n = m * n, 1
    if m > 1 and spread[0] < 0.01 * max(spread[1], 1e-12):
        log.warning(
            "cameras lie on a line along the second ground axis: using 1x%d cells instead of %dx%d", m * n, m, n
        )
        m, n = 1, m * n
    label = np.empty(N, np.int64)
    cells = []
    order = np.lexsort((xy[:, 1], xy[:, 0]))
    cols = np.array_split(order, m)
    xb = [None] + [0.5 * (xy[cols[i][-1], 0] + xy[cols[i + 1][0], 0]) for i in range(m - 1)] + [None]
    for i, col in enumerate(cols):
        col = col[np.lexsort((xy[col, 0], xy[col, 1]))]
        rows = np.array_split(col, n)
        yb = [None] + [0.5 * (xy[rows[j][-1], 1] + xy[rows[j + 1][0], 1]) for j in range(n - 1)] + [None]
        for j, r in enumerate(rows):
            label[r] = len(cells)
            cells.append(((xb[i], yb[j]), (xb[i + 1], yb[j + 1])))
    return cells, label


def in_cell(xy: np.ndarray, cell) -> np.ndarray:
    (x0, y0), (x1, y1) = cell
    m = np.ones(len(xy), bool)
    if x0 is not None:
        m &= xy[:, 0] >= x0
    if x1 is not None:
        m &= xy[:, 0] < x1
    if y0 is not None:
        m &= xy[:, 1] >= y0
    if y1 is not None:
        m &= xy[:, 1] < y1
    return m


def cell_of(xy: np.ndarray, cells) -> np.ndarray:
    lab = np.full(len(xy), -1, np.int64)
    for c, cell in enumerate(cells):
        lab[in_cell(xy, cell) & (lab < 0)] = c
    return lab
