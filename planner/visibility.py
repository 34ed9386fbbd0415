"""Which anchors each camera sees: inside the frustum, in front, and not occluded, decided with
a low-resolution depth buffer over all anchors (the nearest anchor per buffer pixel wins, as in
painter's order). Anchors are bucketed on a ground grid so each camera only projects the buckets
whose boxes touch its frustum. Pure numpy; memory O(anchors + visible anchors of one camera)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np


@dataclass
class CameraSet:
    """Cameras in the aligned frame as arrays (one camera model: pinhole, world->camera)."""

    K: np.ndarray  # [C,3,3]
    R: np.ndarray  # [C,3,3]
    t: np.ndarray  # [C,3]
    width: np.ndarray  # [C]
    height: np.ndarray  # [C]

    @property
    def centers(self) -> np.ndarray:
        return -np.einsum("cji,cj->ci", self.R, self.t)

    def __len__(self):
        return len(self.K)


class AnchorGrid:
    """Anchors sorted into G x G ground buckets with per-bucket 3D boxes."""

    def __init__(self, xyz: np.ndarray, voxel: np.ndarray, G: int = 64):
        self.xyz, self.voxel = xyz, voxel
        lo, hi = xyz[:, :2].min(0), xyz[:, :2].max(0)
        size = np.maximum(hi - lo, 1e-9) / G
        ij = np.clip(((xyz[:, :2] - lo) / size).astype(np.int64), 0, G - 1)
        key = ij[:, 0] * G + ij[:, 1]
        self.order = np.argsort(key, kind="stable")
        ks = key[self.order]
        self.start = np.searchsorted(ks, np.arange(G * G))
        self.stop = np.searchsorted(ks, np.arange(G * G), side="right")
        nonempty = self.stop > self.start
        self.buckets = np.nonzero(nonempty)[0]
        pad = voxel.max()
        bmin = np.full((G * G, 3), np.inf)
        bmax = np.full((G * G, 3), -np.inf)
        np.minimum.at(bmin, key, xyz - pad)
        np.maximum.at(bmax, key, xyz + pad)
        self.bmin, self.bmax = bmin[self.buckets], bmax[self.buckets]
        corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3)
        self.corners = np.where(corners[None].astype(bool), self.bmax[:, None], self.bmin[:, None])  # [B,8,3]

    def candidates(self, K, R, t, w, h) -> np.ndarray:
        """Anchor indices in buckets whose box may intersect the frustum."""
        Xc = self.corners @ R.T + t  # [B,8,3]
        z = Xc[..., 2]
        front = z > 1e-6
        uv = (Xc @ K.T)[..., :2] / np.where(front, z, 1.0)[..., None]
        # conservative: a box is culled only if all corners are behind, or all in front but off one side
        all_behind = ~front.any(1)
        allf = front.all(1)
        off = allf & (
            (uv[..., 0] < 0).all(1) | (uv[..., 0] > w).all(1) | (uv[..., 1] < 0).all(1) | (uv[..., 1] > h).all(1)
        )
        keep = self.buckets[~(all_behind | off)]
        if len(keep) == 0:
            return np.zeros(0, np.int64)
        return np.concatenate([self.order[self.start[b] : self.stop[b]] for b in keep])


def buffer_scale(cams: CameraSet, xyz: np.ndarray, pixel_voxel: float, factor: float = 1.5) -> np.ndarray:
    """Depth-buffer downsampling per camera: one buffer pixel ~ `factor` projected coarse voxels
    at the camera's median anchor depth, so the buffer has no holes between anchors."""
    out = np.ones(len(cams))
    sample = xyz[:: max(1, len(xyz) // 5000)]
    for c in range(len(cams)):
        z = sample @ cams.R[c][2] + cams.t[c][2]
        z = z[z > 0]
        if len(z):
            out[c] = max(1.0, factor * pixel_voxel * cams.K[c][0, 0] / np.median(z))
    return out


def visible_anchors(
    cams: CameraSet, grid: AnchorGrid, scale: np.ndarray
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Yield (camera index, visible anchor indices, their camera depths) for each camera."""
    xyz, vox = grid.xyz, grid.voxel
    for c in range(len(cams)):
        K, R, t, w, h = cams.K[c], cams.R[c], cams.t[c], cams.width[c], cams.height[c]
        idx = grid.candidates(K, R, t, w, h)
        if len(idx) == 0:
            yield c, idx, np.zeros(0)
            continue
        Xc = xyz[idx] @ R.T + t
        z = Xc[:, 2]
        front = z > 1e-6
        idx, Xc, z = idx[front], Xc[front], z[front]
        uv = (Xc @ K.T)[:, :2] / z[:, None]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        idx, uv, z = idx[inside], uv[inside], z[inside]
        s = scale[c]
        bw, bh = int(np.ceil(w / s)), int(np.ceil(h / s))
        pix = (uv[:, 1] / s).astype(np.int64) * bw + (uv[:, 0] / s).astype(np.int64)
        zbuf = np.full(bw * bh, np.inf)
        np.minimum.at(zbuf, pix, z)
        # depth-test tolerance: two voxels plus the depth a buffer pixel spans on a surface at <= 63 deg
        tol = 2.0 * vox[idx] + 2.0 * s * zbuf[pix] / K[0, 0]
        vis = z <= zbuf[pix] + tol
        yield c, idx[vis], z[vis]
