"""The ground backdrop (`scene.background: ground`): what renders show where no Gaussian covers a
pixel. The training photos are projected onto the ground plane into a coarse texture (a few
training pixels a texel), and the texels no photo frames are filled from the ones around them
(normalised convolution, widening until every texel has a value), with the texture's grain
mirrored across the edge of what the photos frame. A held-out view that looks past the survey's
edge then shows the forest, the water or the field that the photos show next to it, continued,
instead of one colour for the whole world or a smear. Rays that never meet the ground, or meet it
far off (worker.ground's far field), show the sky map: the photos' own colours in that direction
where oblique photos show sky or horizon, else (nadir surveys) the photos' mean colour.

A backdrop is not learned: it is the best guess for pixels nothing can be learned for (no
training photo frames them; their pattern is made up), and it lies under the model, hidden
wherever the model is opaque."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from core.exposure import at_median
from worker.ground import MAX_RANGE, far_field, far_pixels, ground_height, ground_hits


@dataclass
class Backdrop:
    height: float  # the ground plane z = height in the plan's aligned frame
    origin: tuple[float, float]  # aligned x, y of the texture's corner (texel (0, 0) starts there)
    texel: float  # texel side, scene units
    texture: np.ndarray  # [ny, nx, 3] float32 RGB, row j at y = origin_y + (j + 0.5) texel
    sky: np.ndarray  # [3] float32 RGB where a ray does not meet the ground (no sky_map)
    # where the photos show sky or far field: their colours by direction (`build_sky_map`), shown
    # on the pixels worker.ground.far_pixels calls far
    sky_map: Optional[np.ndarray] = None
    max_range: float = MAX_RANGE

    def state(self) -> dict:
        s = {
            "height": float(self.height),
            "origin": [float(x) for x in self.origin],
            "texel": float(self.texel),
            "texture": torch.from_numpy(np.ascontiguousarray(self.texture, np.float32)),
            "sky": [float(x) for x in self.sky],
        }
        if self.sky_map is not None:
            s.update(
                sky_map=torch.from_numpy(np.ascontiguousarray(self.sky_map, np.float32)),
                max_range=float(self.max_range),
            )
        return s

    @classmethod
    def from_state(cls, s: dict) -> "Backdrop":
        arr = lambda x: (x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(np.float32)
        sky_map = s.get("sky_map")  # absent in models merged before sky maps
        return cls(
            float(s["height"]),
            tuple(s["origin"]),
            float(s["texel"]),
            arr(s["texture"]),
            np.asarray(s["sky"], np.float32),
            None if sky_map is None else arr(sky_map),
            float(s.get("max_range", MAX_RANGE)),
        )

    def image(self, view) -> torch.Tensor:
        """[H, W, 3] backdrop seen by `view` (worker.views.View, aligned frame), on its device."""
        dev = view.K.device
        dt = torch.float32
        d, lam, x, y = ground_hits(view, self.height)
        hit = lam > 0
        ny, nx = self.texture.shape[:2]
        gx = (x - self.origin[0]) / (self.texel * nx) * 2 - 1  # align_corners=False: texel centres
        gy = (y - self.origin[1]) / (self.texel * ny) * 2 - 1
        grid = torch.stack([gx, gy], -1).where(hit[..., None], torch.zeros(1, dtype=dt, device=dev))
        tex = torch.from_numpy(self.texture).to(dev).permute(2, 0, 1)[None]
        img = torch.nn.functional.grid_sample(
            tex, grid[None].clamp(-2, 2), mode="bilinear", padding_mode="border", align_corners=False
        )[0].permute(1, 2, 0)
        if self.sky_map is None:
            return torch.where(hit[..., None], img, torch.as_tensor(self.sky, dtype=dt, device=dev))
        far = far_pixels(view, self.height, self.max_range)
        return torch.where(far[..., None], sky_lookup(self.sky_map, d), img)


SKY_LOW = -30.0  # the sky map's lowest elevation, degrees (far field just under the horizon)
SKY_BIN = 2.0  # degrees a bin, in azimuth and elevation


def sky_coords(d) -> tuple:
    """Azimuth in [-180, 180) and elevation in [-90, 90] degrees of directions `d` [..., 3] (z up);
    numpy or torch."""
    lib = torch if isinstance(d, torch.Tensor) else np
    n = lib.sqrt((d**2).sum(-1))
    az = lib.arctan2(d[..., 1], d[..., 0]) * (180 / np.pi)
    el = lib.arcsin(lib.clip(d[..., 2] / n, -1, 1)) * (180 / np.pi)
    return az, el


def sky_lookup(sky_map: np.ndarray, d: torch.Tensor) -> torch.Tensor:
    """[..., 3] the sky map's colour in the directions `d` [..., 3] (bilinear, wrapping in azimuth)."""
    az, el = sky_coords(d)
    m = torch.from_numpy(sky_map).to(d.device, torch.float32).permute(2, 0, 1)
    m = torch.cat([m[..., -1:], m, m[..., :1]], -1)[None]  # one wrapped column a side
    ne, na = sky_map.shape[:2]
    gx = ((az + 180) / SKY_BIN + 1) / (na + 2) * 2 - 1
    gy = ((el - SKY_LOW) / SKY_BIN) / ne * 2 - 1
    grid = torch.stack([gx, gy], -1).to(torch.float32).reshape(1, -1, 1, 2)
    out = torch.nn.functional.grid_sample(m, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, :, 0].T.reshape(*d.shape[:-1], 3).to(d.dtype)


def build_sky_map(
    scene,
    T: np.ndarray,
    indices,
    height: float,
    anchors: Optional[torch.Tensor] = None,
    max_range: float = MAX_RANGE,
    cell: Optional[int] = None,
    min_fraction: float = 0.002,
    max_side: int = 256,
    response=None,
):
    """[ne, na, 3] the photos' colours by direction over their far pixels (worker.ground; with
    `anchors` [N,3], the model's, less what they lie near, as in training): sky,
    horizon and distant fields, which no ground texture can hold. None when the photos show
    (almost) none of it (nadir surveys). Bins no photo saw take the colour of the bins around
    them (no grain: sky is smooth). Each view is tested at most `max_side` pixels a side (a
    2° bin spans tens of pixels), so a survey of thousands of nadir photos pays seconds."""
    import dataclasses

    import cv2

    from worker.ground import default_cell
    from worker.views import aligned_views

    ne, na = int(round((90 - SKY_LOW) / SKY_BIN)), int(round(360 / SKY_BIN))
    S, N = np.zeros((ne, na, 3)), np.zeros((ne, na))
    total = 0
    for full in aligned_views(scene, T, indices):
        st = max(1, -(-max(full.width, full.height) // max_side))  # every st-th pixel
        K = full.K.clone()
        K[:2] /= st
        v = dataclasses.replace(full, K=K, width=full.width // st, height=full.height // st)
        c = max(1, round((cell or default_cell(max(full.width, full.height))) / st))
        far = far_field(v, height, anchors, c, max_range).numpy()
        total += far.size
        if not far.any():
            continue
        d = ground_hits(v, height)[0].numpy()[far]
        rows, cols = [((np.nonzero(far)[k] + 0.5) * st).astype(int) for k in (0, 1)]  # the full-size pixels
        px_per_bin = SKY_BIN / 180 * np.pi * float(full.K[0, 0])
        # at the survey's exposure, as the model: renders move both to their photo's
        col = at_median(
            cv2.GaussianBlur(scene.image(v.index), (0, 0), max(0.5, px_per_bin / 2))[rows, cols],
            scene.gain(v.index),
            response,
        )
        m = scene.mask_u8(v.index)
        w = np.ones(len(col)) if m is None else (m[rows, cols] > 0).astype(float)
        az, el = sky_coords(d)
        ia = np.clip(((az + 180) / SKY_BIN).astype(int), 0, na - 1)
        ie = np.clip(((el - SKY_LOW) / SKY_BIN).astype(int), 0, ne - 1)
        np.add.at(S, (ie, ia), col * w[:, None])
        np.add.at(N, (ie, ia), w)
    if total == 0 or N.sum() < min_fraction * total:
        return None
    tex = np.where(N[..., None] > 0, S / np.maximum(N, 1e-12)[..., None], 0.0)
    return fill_gaps(tex, N, grain=False)


def _ground_hits(cam, T: np.ndarray, height: float, n: int = 9, max_range: float = 10.0) -> np.ndarray:
    """[k, 2] aligned x, y where an n x n grid of the camera's pixel rays meets the ground, rays
    farther than `max_range` times the camera's height above it left out (the horizon)."""
    uu, vv = np.meshgrid(np.linspace(0, cam.width, n), np.linspace(0, cam.height, n))
    d = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3) @ np.linalg.inv(cam.K).T
    da = (d @ cam.R) @ T[:3, :3].T
    c = T[:3, :3] @ cam.center + T[:3, 3]
    hgt = abs(c[2] - height)
    lam = (height - c[2]) / np.where(np.abs(da[:, 2]) < 1e-9, -1e-9, da[:, 2])
    X = c + lam[:, None] * da
    ok = (lam > 0) & (np.linalg.norm(X[:, :2] - c[:2], axis=1) < max_range * max(hgt, 1e-9))
    return X[ok, :2]


def _remap(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of `img` at pixel coordinates (u, v) (OpenCV's remap, any count)."""
    import cv2

    n, w = len(u), 1024
    rows = max(1, (n + w - 1) // w)
    U, V = np.zeros(rows * w, np.float32), np.zeros(rows * w, np.float32)
    U[:n], V[:n] = u, v
    out = cv2.remap(img, U.reshape(rows, w), V.reshape(rows, w), cv2.INTER_LINEAR)
    return out.reshape(rows * w, -1)[:n]


def _nearest_known(known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per texel, the row and column of the nearest texel in `known` (itself where known)."""
    import cv2

    _, lab = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    ky, kx = np.nonzero(known)  # labels number the known texels in this (row-major) order
    order = np.zeros(lab.max() + 1, np.int64)
    order[lab[ky, kx]] = np.arange(len(ky))
    i = order[lab]
    return ky[i], kx[i]


def mirrored_grain(texture: np.ndarray, known: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """[ny, nx, 3] the texture's grain (itself less its `sigma`-texel blur over the known texels)
    where known, and in the gaps the grain of the known texel mirrored across the gap's edge: the
    point as far inside the known texture as the gap texel is outside it (its nearest known texel
    where the mirror lands in a gap too). Reflect padding for an edge of any shape."""
    import cv2

    k = known.astype(np.float32)
    blur = (
        cv2.GaussianBlur(texture * k[..., None], (0, 0), sigma)
        / np.maximum(cv2.GaussianBlur(k, (0, 0), sigma), 1e-6)[..., None]
    )
    grain = np.where(known[..., None], texture - blur, 0.0).astype(np.float32)
    by, bx = _nearest_known(known)
    ny, nx = known.shape
    yy, xx = np.mgrid[0:ny, 0:nx]
    ry, rx = np.clip(2 * by - yy, 0, ny - 1), np.clip(2 * bx - xx, 0, nx - 1)
    miss = ~known[ry, rx]
    ry[miss], rx[miss] = by[ry[miss], rx[miss]], bx[ry[miss], rx[miss]]
    return grain[ry, rx]


def fill_gaps(texture: np.ndarray, weight: np.ndarray, grain: bool = True) -> np.ndarray:
    """Texels of weight 0 take the weighted mean of the texels around them, in a Gaussian window
    that widens (x1.6) until every texel has a value; texels with weight keep theirs. Unlike the
    seeding's `fill_depth` (box windows doubling), the Gaussian weights keep the nearest texels
    in charge far from them, so a texture continues its edge instead of fading to its mean.
    With `grain`, the gaps also get the texture's grain mirrored across their edge
    (`mirrored_grain`): a forest continued looks like a forest, not a smear (its pattern is
    made up: no photo saw it)."""
    import cv2

    known = weight > 0
    out = texture.astype(np.float32).copy()
    if known.all() or not known.any():
        return out
    num, den = (texture * weight[..., None]).astype(np.float32), weight.astype(np.float32)
    have, s = known.copy(), 1.0
    while not have.all():
        n, d = cv2.GaussianBlur(num, (0, 0), s), cv2.GaussianBlur(den, (0, 0), s)
        new = ~have & (d > 1e-4 * d.max())
        out[new] = n[new] / d[new][:, None]
        have |= new
        s *= 1.6
        if s > 4 * max(texture.shape[:2]):
            break
    out[~have] = num.sum((0, 1)) / max(float(den.sum()), 1e-12)
    if grain:
        g = mirrored_grain(out, known)
        out[~known] = np.clip(out[~known] + g[~known], 0, 1)
    return out


def build_backdrop(
    scene,
    T: np.ndarray,
    indices,
    sky: np.ndarray,
    texel_px: float = 4.0,
    margin: float = 0.5,
    max_side: int = 1024,
    max_range: float = MAX_RANGE,
    cell: Optional[int] = None,
    anchors: Optional[torch.Tensor] = None,
    response=None,
) -> Backdrop | None:
    """The ground backdrop from the photos `indices` (masked pixels left out): the plane at the
    median height of the SfM points (aligned frame), over the photos' footprints widened by
    `margin` of their span on every side, `texel_px` training pixels a texel at the median
    camera height (coarser if the texture would pass `max_side` texels a side). The photos at
    the survey's exposure, through the camera's `response` (`core.exposure.at_median`)."""
    import cv2

    from planner.align import apply

    indices = list(indices)
    if not indices or len(scene.points) == 0:
        return None
    T = np.asarray(T, np.float64)
    height = ground_height(apply(T, scene.points))
    cams = [scene.cameras[i] for i in indices]
    hits = [_ground_hits(c, T, height, max_range=max_range) for c in cams]
    if not any(len(h) for h in hits):
        return None
    allh = np.concatenate([h for h in hits if len(h)])
    lo, hi = allh.min(0), allh.max(0)
    span = np.maximum(hi - lo, 1e-6)
    lo, hi = lo - margin * span, hi + margin * span
    cz = np.array([abs((T[:3, :3] @ c.center + T[:3, 3])[2] - height) for c in cams])
    fx = np.array([c.K[0, 0] for c in cams])
    texel = max(texel_px * float(np.median(cz / fx)), float((hi - lo).max()) / max_side)
    nx, ny = (int(np.ceil(x)) for x in (hi - lo) / texel)
    Ti = np.linalg.inv(T)
    S = np.zeros((ny, nx, 3))
    N = np.zeros((ny, nx))
    for i, c, h in zip(indices, cams, hits):
        if not len(h):
            continue
        (x0, y0), (x1, y1) = np.floor((h.min(0) - lo) / texel).astype(int), np.ceil((h.max(0) - lo) / texel).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, nx), min(y1, ny)
        jj, ii = np.mgrid[y0:y1, x0:x1]
        Xa = np.stack([lo[0] + (ii + 0.5) * texel, lo[1] + (jj + 0.5) * texel, np.full(ii.shape, height)], -1).reshape(
            -1, 3
        )
        uv, z = c.project(apply(Ti, Xa))
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= c.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= c.height - 1)
        if not ok.any():
            continue
        px = texel * c.K[0, 0] / max(abs((T[:3, :3] @ c.center + T[:3, 3])[2] - height), 1e-9)  # a texel, pixels
        img = at_median(cv2.GaussianBlur(scene.image(i), (0, 0), max(0.5, px / 2)), scene.gain(i), response)
        col = _remap(img, uv[ok, 0] - 0.5, uv[ok, 1] - 0.5)
        w = np.ones(int(ok.sum()))
        m = scene.mask_u8(i)
        if m is not None:
            w = _remap((m > 0).astype(np.float32), uv[ok, 0] - 0.5, uv[ok, 1] - 0.5)[:, 0]
        flat = (jj.reshape(-1)[ok], ii.reshape(-1)[ok])
        np.add.at(S, flat, col * w[:, None])
        np.add.at(N, flat, w)
    tex = np.where(N[..., None] > 0, S / np.maximum(N, 1e-12)[..., None], 0.0)
    sky_map = build_sky_map(scene, T, indices, height, anchors, max_range, cell, response=response)
    return Backdrop(
        height,
        (float(lo[0]), float(lo[1])),
        float(texel),
        fill_gaps(tex, N),
        np.asarray(sky, np.float32),
        sky_map,
        max_range,
    )
