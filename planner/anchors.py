"""Level-of-detail anchors (Octree-GS): level i holds the unique voxel centres of the SfM points
at voxel size v_i = v_0 / fork^i. K and v_0 come from the scene unless set."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Levels:
    """The anchor lattice: level i has voxels of v0 / fork^i, all anchored at `origin` (so finer
    voxels nest in coarser ones and densification lands on the planner's voxels), and the level
    rule a camera at distance d renders with."""
    K: int
    v0: float
    fork: int
    d_min: float
    d_max: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)   # plans before the origin was stored: 0

    def voxel(self, level) -> np.ndarray:
        return self.v0 / self.fork ** np.asarray(level, float)

    def level_for(self, d: np.ndarray) -> np.ndarray:
        """L(d) = round(log_fork(d_max / d)) in [0, K-1], d the Euclidean camera distance: the one
        rule of the planner's cell expansion and of training (`worker.train.level_fn`)."""
        x = np.round(np.log(self.d_max / np.maximum(d, 1e-12)) / np.log(self.fork))
        return np.clip(x, 0, self.K - 1).astype(np.int64)

    def keys(self, xyz, level: int):
        """Integer voxel coordinates of points at `level` (numpy arrays or torch tensors)."""
        o = xyz.new_tensor(self.origin) if hasattr(xyz, "new_tensor") else np.asarray(self.origin)
        q = (xyz - o) // float(self.voxel(level))
        return q.long() if hasattr(q, "long") else q.astype(np.int64)

    def centres(self, keys, level: int):
        """Voxel centres of integer coordinates at `level` (float32 tensors, float64 arrays)."""
        v = float(self.voxel(level))
        if hasattr(keys, "new_tensor"):
            c = (keys.float() + 0.5) * v
            return c + c.new_tensor(self.origin)
        return np.asarray(self.origin) + (keys + 0.5) * v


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
    origin = tuple(float(x) for x in points.min(0)) if len(points) else (0.0, 0.0, 0.0)
    return Levels(int(max(1, K)), float(v0), int(fork), float(d_min), float(d_max), origin)


def build_anchors(points: np.ndarray, levels: Levels):
    """-> xyz [A,3] voxel centres, level [A]. Sort-based unique: O(P log P) time, O(P) memory."""
    xyz, lev = [], []
    for i in range(levels.K):
        u = np.unique(levels.keys(points, i), axis=0)
        xyz.append(levels.centres(u, i))
        lev.append(np.full(len(u), i, np.int8))
    return np.concatenate(xyz), np.concatenate(lev)
