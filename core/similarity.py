"""Similarity transforms x -> s R x + t: the least-squares fit between point sets (Umeyama
1991, weighted), its 2D form, a robust fit that down-weights outliers, and the 4x4 matrix form
that the plan and the outputs carry."""

from __future__ import annotations

from typing import Optional

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, w: Optional[np.ndarray] = None) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising sum_i w_i |dst_i - (s R src_i + t)|^2 for [N,D] point sets (D = 2 or
    3), R a proper rotation."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    w = np.ones(len(src)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    A, B = src - ms, dst - md
    cov = (B * w[:, None]).T @ A
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(src.shape[1])
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[-1, -1] = -1
    R = U @ D @ Vt
    var = float(w @ (A**2).sum(1))
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, md - s * R @ ms


def apply_sim(sim: tuple[float, np.ndarray, np.ndarray], X: np.ndarray) -> np.ndarray:
    s, R, t = sim
    return s * np.asarray(X, float) @ R.T + t


def robust_umeyama(
    src: np.ndarray, dst: np.ndarray, iters: int = 20, seed: int = 0
) -> tuple[tuple[float, np.ndarray, np.ndarray], np.ndarray]:
    """A similarity fit that outliers do not pull: the best of minimal-sample fits by median
    residual (least median of squares), then iteratively reweighted least squares with Tukey's
    biweight at 4.685 robust sigmas. Returns (sim, inlier mask: weight > 0)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    n, dim = src.shape
    rng = np.random.default_rng(seed)
    best, best_med = umeyama(src, dst), np.inf
    k = 2 if dim == 2 else 3
    if n > k + 1:
        for _ in range(min(300, n * (n - 1))):
            pick = rng.choice(n, k, replace=False)
            if np.linalg.matrix_rank(src[pick] - src[pick].mean(0), tol=1e-9 * (np.abs(src).max() + 1)) < k - 1:
                continue
            sim = umeyama(src[pick], dst[pick])
            med = np.median(np.linalg.norm(apply_sim(sim, src) - dst, axis=1))
            if med < best_med:
                best, best_med = sim, med
    sim = best
    w = np.ones(n)
    for _ in range(iters):
        r = np.linalg.norm(apply_sim(sim, src) - dst, axis=1)
        sigma = max(1.4826 * np.median(r), 1e-9 * (np.abs(dst).max() + 1))
        u = r / (4.685 * sigma)
        w = np.where(u < 1, (1 - u**2) ** 2, 0.0)
        if (w > 0).sum() < k:
            w = np.ones(n)
        sim = umeyama(src, dst, w)
    return sim, w > 0


def matrix(sim: tuple[float, np.ndarray, np.ndarray]) -> np.ndarray:
    """4x4 homogeneous form of a 3D similarity."""
    s, R, t = sim
    M = np.eye(4)
    M[:3, :3] = s * np.asarray(R)
    M[:3, 3] = t
    return M


def decompose(M: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) of a 4x4 similarity matrix."""
    M = np.asarray(M, float)
    s = float(np.cbrt(np.linalg.det(M[:3, :3])))
    return s, M[:3, :3] / s, M[:3, 3].copy()
