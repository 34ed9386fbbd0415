"""Level-of-detail anchors (Octree-GS): level i holds the unique voxel centres of the SfM points
at voxel size v_i = v_0 / fork^i. K and v_0 come from the scene unless set."""

from __future__ import annotations

from dataclasses import dataclass, replace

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
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # plans before the origin was stored: 0

    def voxel(self, level) -> np.ndarray:
        return self.v0 / self.fork ** np.asarray(level, float)

    def level_for(self, d: np.ndarray) -> np.ndarray:
        """L(d) = round(log_fork(d_max / d)) in [0, K-1], d the Euclidean camera distance: the one
        rule of the planner's cell expansion and of training (`worker.views.level_fn`)."""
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


def point_spacing(points: np.ndarray, sample: int = 200_000, seed: int = 0) -> float:
    """Median distance from an SfM point to its nearest neighbour (over at most `sample` points,
    each against all): how far apart the points the anchors grow from lie."""
    import open3d as o3d

    if len(points) < 2:
        return 0.0
    p = points.astype(np.float32)
    q = p if len(p) <= sample else p[np.random.default_rng(seed).choice(len(p), sample, replace=False)]
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(p))
    nns.knn_index()
    _, d2 = nns.knn_search(o3d.core.Tensor(q), 2)
    return float(np.median(np.sqrt(d2.numpy()[:, 1])))


def derive_levels(points, dists, K=None, v0=None, fork=2, base_layer=7, min_voxel=None) -> Levels:
    """K spans the camera distances (one level per fork of distance); v0 unset: the scene extent
    over fork^base_layer (GigaGS; `resolution_v0` refines it to the photos' resolution)."""
    d_max, d_min = np.quantile(dists, 0.999), np.quantile(dists, 0.001)
    if K is None:
        K = int(round(np.log(d_max / d_min) / np.log(fork))) + 1
    if v0 is None:
        lo, hi = np.quantile(points, 0.005, 0), np.quantile(points, 0.995, 0)
        v0 = float(np.linalg.norm(hi - lo)) / fork**base_layer
    if min_voxel is not None:
        K = max(1, min(K, int(np.floor(np.log(v0 / min_voxel) / np.log(fork))) + 1))
    origin = tuple(float(x) for x in points.min(0)) if len(points) else (0.0, 0.0, 0.0)
    return Levels(int(max(1, K)), float(v0), int(fork), float(d_min), float(d_max), origin)


def cell_anchor_count(points: np.ndarray, levels: Levels, cell: np.ndarray) -> int:
    """The most anchors `build_anchors` makes over the points of one cell (`cell`: each point's
    cell), without building them: unique (cell, voxel) keys per level, packed into one integer."""
    most = 0
    for i in range(levels.K):
        k = levels.keys(points, i)
        k = k - k.min(0)
        span = k.max(0) + 1
        packed = ((np.maximum(cell, 0).astype(np.int64) * span[0] + k[:, 0]) * span[1] + k[:, 1]) * span[2] + k[:, 2]
        u = np.unique(packed)
        most += int(np.bincount(u // int(span.prod())).max()) if len(u) else 0
    return most


def resolution_v0(
    points: np.ndarray, levels: Levels, focal: float, anchor_px: float, budget: int, cell: np.ndarray
) -> float:
    """The coarsest voxel that makes the finest level's `anchor_px` pixels of the nearest photos
    (d_min / focal a pixel; `focal` in pixels of the training images), refining the extent's
    `levels.v0` in fork steps no further than the SfM points' spacing (coarser levels must bridge
    neighbouring points) nor past `budget` anchors in one cell (`cell`: each point's cell). The
    extent alone ignores the photos: the 640x480 city's finest anchors were 7 pixels wide and its
    flat depth error twice the 1.8-pixel lattice's (docs/benchmarks.md)."""
    target = levels.fork ** (levels.K - 1) * anchor_px * levels.d_min / focal
    target = max(target, point_spacing(points))
    if target >= levels.v0:
        return levels.v0
    fits = lambda v: cell_anchor_count(points, replace(levels, v0=v), cell) <= budget
    v = levels.v0
    while v / levels.fork > target and fits(v / levels.fork):
        v /= levels.fork
    if v / levels.fork <= target and fits(target):
        return float(target)
    return float(v)


def build_anchors(points: np.ndarray, levels: Levels):
    """-> xyz [A,3], level [A]: one anchor per occupied voxel of each level, at the centroid of
    its points (inside the voxel: its key is the voxel's). A voxel centre would put a
    flat ground's Gaussians up to half a voxel off the surface (their offsets start at zero),
    the same way all over a level ground. Sort-based unique: O(P log P) time, O(P) memory."""
    xyz, lev = [], []
    for i in range(levels.K):
        u, inv, n = np.unique(levels.keys(points, i), axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        c = np.stack([np.bincount(inv, weights=points[:, d], minlength=len(u)) for d in range(3)], 1) / n[:, None]
        # kept 1 % of a voxel inside its faces: float32 (training) must find the same voxel
        v = float(levels.voxel(i))
        lo = levels.centres(u, i) - 0.49 * v
        xyz.append(np.clip(c, lo, lo + 0.98 * v))
        lev.append(np.full(len(u), i, np.int8))
    return np.concatenate(xyz), np.concatenate(lev)


def anchor_normals(xyz: np.ndarray, points: np.ndarray, k: int = 16, max_flatness: float = 0.1) -> np.ndarray:
    """[A,3] unit surface normals of the SfM points around each anchor (PCA of its k nearest
    points), zero where they are not planar (smallest / middle eigenvalue above `max_flatness`:
    an edge, a corner, foliage). Training uses them as an orientation prior: a wall's Gaussians
    otherwise start, like everything the shared decoders make, as flat discs lying horizontally."""
    import open3d as o3d

    if len(points) < k or len(xyz) == 0:
        return np.zeros((len(xyz), 3), np.float32)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points.astype(np.float32)))
    nns.knn_index()
    idx, _ = nns.knn_search(o3d.core.Tensor(xyz.astype(np.float32)), k)
    nb = points[idx.numpy().astype(np.int64)]  # [A,k,3]
    c = nb - nb.mean(1, keepdims=True)
    w, v = np.linalg.eigh(np.einsum("aki,akj->aij", c, c))  # ascending eigenvalues
    n = v[:, :, 0]
    n = n * np.where(n[:, 2:3] < 0, -1.0, 1.0)  # a sign convention only
    flat = w[:, 0] / np.maximum(w[:, 1], 1e-300)
    return np.where((flat <= max_flatness)[:, None], n, 0.0).astype(np.float32)
