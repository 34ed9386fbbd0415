"""Level-of-detail anchors (Octree-GS): level i holds the unique voxel centres of the SfM points
at voxel size v_i = v_0 / fork^i. K and v_0 come from the scene unless set."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Levels:
    K: int
    v0: float
    fork: int
    d_min: float
    d_max: float

    def voxel(self, level) -> np.ndarray:
        return self.v0 / self.fork ** np.asarray(level, float)

    def level_for(self, d: np.ndarray, floor: bool) -> np.ndarray:
        """L(d) = log_fork(d_max / d), floored (cell expansion) or rounded (training), in [0, K-1]."""
        x = np.log(self.d_max / np.maximum(d, 1e-12)) / np.log(self.fork)
        x = np.floor(x) if floor else np.round(x)
        return np.clip(x, 0, self.K - 1).astype(np.int64)


def point_camera_distances(points, track_offsets, track_cams, centers) -> np.ndarray:
    pidx = np.repeat(np.arange(len(points)), np.diff(track_offsets))
    return np.linalg.norm(points[pidx] - centers[track_cams], axis=1)


def derive_levels(points, dists, K=None, v0=None, fork=2, base_layer=7, min_voxel=None) -> Levels:
    d_max, d_min = np.quantile(dists, 0.999), np.quantile(dists, 0.001)
    if K is None:
        K = int(round(np.log(d_max / d_min) / np.log(fork))) + 1
    if v0 is None:
        lo, hi = np.quantile(points, 0.005, 0), np.quantile(points, 0.995, 0)
        v0 = float(np.linalg.norm(hi - lo)) / fork ** base_layer
    if min_voxel is not None:
        K = max(1, min(K, int(np.floor(np.log(v0 / min_voxel) / np.log(fork))) + 1))
    return Levels(int(max(1, K)), float(v0), int(fork), float(d_min), float(d_max))


def build_anchors(points: np.ndarray, levels: Levels):
    """-> xyz [A,3] voxel centres, level [A]. Sort-based unique: O(P log P) time, O(P) memory."""
    xyz, lev = [], []
    origin = points.min(0)
    for i in range(levels.K):
        v = levels.voxel(i)
        q = np.floor((points - origin) / v).astype(np.int64)
        u = np.unique(q, axis=0)
        xyz.append(origin + (u + 0.5) * v)
        lev.append(np.full(len(u), i, np.int8))
    return np.concatenate(xyz), np.concatenate(lev)
