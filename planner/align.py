"""Up-axis alignment: a rigid transform from the SfM world into a frame whose third axis is up.

The up axis is the normal of the dominant ground plane of the sparse points (PCA start, then a
RANSAC refinement restricted to near-PCA normals, so a large roof cannot win), oriented towards
the cameras. Without enough points, the cameras' mean viewing direction (aerial sets look down)
is used. The first ground axis follows the longest spread of the camera centres."""

from __future__ import annotations

import numpy as np


def _rotation_to(up: np.ndarray, first: np.ndarray | None = None) -> np.ndarray:
    """Rotation R (rows = new axes in world coords) with R @ up = e_z."""
    z = up / np.linalg.norm(up)
    ref = first if first is not None else np.array([1.0, 0, 0])
    x = ref - (ref @ z) * z
    if np.linalg.norm(x) < 1e-6:
        ref = np.array([0, 1.0, 0]) if abs(z[1]) < 0.9 else np.array([1.0, 0, 0])
        x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def estimate_up(points: np.ndarray, centers: np.ndarray, forwards: np.ndarray, seed: int = 0) -> np.ndarray:
    """Unit up vector in the world frame."""
    view_down = forwards.mean(0)
    if len(points) < 50:
        return -view_down / np.linalg.norm(view_down)
    c = np.median(points, 0)
    X = points - c
    _, _, vt = np.linalg.svd(X[:: max(1, len(X) // 20000)], full_matrices=False)
    n0 = vt[2]
    rng = np.random.default_rng(seed)
    spread = np.sqrt(np.abs(np.linalg.eigvalsh(np.cov(X.T))))
    thr = 0.01 * spread.max()
    best, best_n = -1, n0
    for _ in range(300):
        s = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        if abs(n @ n0) < np.cos(np.deg2rad(30)):
            continue
        inl = np.abs((points - s[0]) @ n) < thr
        if inl.sum() > best:
            best, best_n, best_inl = inl.sum(), n, inl
    if best > 0:
        P = points[best_inl]
        _, _, vt = np.linalg.svd(P - P.mean(0), full_matrices=False)
        best_n = vt[2]
    up = best_n
    if (centers.mean(0) - c) @ up < 0:
        up = -up
    return up / np.linalg.norm(up)


def alignment(
    points: np.ndarray, centers: np.ndarray, forwards: np.ndarray, up: np.ndarray | None = None, seed: int = 0
) -> np.ndarray:
    """4x4 world -> aligned. Origin at the points' median ground position."""
    up = estimate_up(points, centers, forwards, seed) if up is None else np.asarray(up, float) / np.linalg.norm(up)
    cc = centers - centers.mean(0)
    cc = cc - np.outer(cc @ up, up)
    first = None
    if len(cc) >= 2 and np.abs(cc).max() > 0:
        _, _, vt = np.linalg.svd(cc, full_matrices=False)
        first = vt[0]
    R = _rotation_to(up, first)
    origin = np.median(points, 0) if len(points) else centers.mean(0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ origin
    return T


def apply(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ T[:3, :3].T + T[:3, 3]
