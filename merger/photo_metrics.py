"""Per-pixel scores of renders against real photos (float RGB in [0, 1], numpy): holes and
smears, how many training photos see each pixel, textured against smooth pixels, and how much
of a held-out view's error is its exposure. `bench/real.py` reports them per view."""

from __future__ import annotations

import numpy as np


def local_std(gray: np.ndarray, k: int = 7) -> np.ndarray:
    import cv2

    m = cv2.blur(gray, (k, k))
    return np.sqrt(np.maximum(cv2.blur(gray * gray, (k, k)) - m * m, 0))


def bad_pixels(render: np.ndarray, photo: np.ndarray) -> dict:
    """Pixels (float RGB in [0,1]) that render black (luma < 0.03) or flat (7x7 std < 0.004)
    where the photo is neither (luma > 0.1, std > 0.02): what the eye reads as holes and smears."""
    w = np.array([0.299, 0.587, 0.114], np.float32)
    lr, lp = render @ w, photo @ w
    sr, sp = local_std(lr), local_std(lp)
    black = (lr < 0.03) & (lp > 0.1)
    flat = (sr < 0.004) & (sp > 0.02) & ~black
    return {
        "black": black,
        "flat": flat,
        "black_frac": float(black.mean()),
        "flat_frac": float(flat.mean()),
        "bad_frac": float((black | flat).mean()),
    }


def views_seeing(scene, test_index: int, train_idx, depth: np.ndarray) -> np.ndarray:
    """[H,W] int: how many training photos see (frame) each pixel's surface point of the test
    view. The surface point is the render's depth where it has one, else the ground plane fitted
    to the SfM points. A point one photo sees has no parallax to place it; the
    count matters most for smooth ground (`textured` splits the rest off)."""
    P = scene.points
    c0 = P.mean(0)
    n = np.linalg.svd(P - c0, full_matrices=False)[2][2]
    cam = scene.cameras[test_index]
    H, W = cam.height, cam.width
    vv, uu = np.mgrid[0:H, 0:W]
    d = np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu)], -1).reshape(-1, 3) @ np.linalg.inv(cam.K).T
    dw = d @ cam.R  # world directions with camera z = 1
    lam = ((c0 - cam.center) @ n) / np.where(np.abs(dw @ n) < 1e-9, 1e-9, dw @ n)
    z = depth.reshape(-1)
    lam = np.where(z > 0, z, lam)
    X = cam.center + lam[:, None] * dw
    count = np.zeros(len(X), np.int32)
    for j in train_idx:
        uv, zc = scene.cameras[j].project(X)
        cj = scene.cameras[j]
        count += (zc > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cj.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cj.height)
    return count.reshape(H, W)


def seen_by_training(scene, test_index: int, train_idx, depth: np.ndarray) -> np.ndarray:
    """[H,W] bool: the test view's pixels whose surface point some training photo sees (inside its
    frame). Pixels no training photo sees are extrapolation: nothing can be learned there, so they
    are scored apart."""
    return views_seeing(scene, test_index, train_idx, depth) > 0


VIEW_BINS = ("0", "1", "2", "3", "4+")
# the picture's colour per bin: none and one photo warm, four or more green
COUNT_RGB = np.array([[0.85, 0.1, 0.1], [1.0, 0.55, 0.0], [1.0, 0.95, 0.2], [0.55, 0.9, 0.3], [0.1, 0.7, 0.25]])


def rounded(bins: dict) -> dict:
    """`by_views` for a JSON line: {bin: {"frac", "psnr"}}."""
    return {
        b: {"frac": round(f, 3), "psnr": None if e is None else round(float(-10 * np.log10(max(e, 1e-12))), 2)}
        for b, (f, e) in bins.items()
    }


def by_views(render: np.ndarray, photo: np.ndarray, count: np.ndarray) -> dict:
    """Share of the image and squared error per number of training photos that see a pixel
    (0, 1, 2, 3, 4 or more): {bin: [fraction, mse]}; `pooled_by_views` turns them into PSNR."""
    err = ((render.astype(np.float64) - photo) ** 2).mean(-1)
    out = {}
    for k, b in enumerate(VIEW_BINS):
        m = count >= 4 if b == "4+" else count == k
        out[b] = [float(m.mean()), float(err[m].mean()) if m.any() else None]
    return out


def textured(photo: np.ndarray) -> np.ndarray:
    """[H,W] bool: the photo's textured pixels, 7x7 luma deviation over 0.05 (on a forest flight,
    the canopy)."""
    return local_std(photo.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) > 0.05


def pooled_by_views(bins: list[dict]) -> dict:
    """{bin: {"frac", "psnr"}} over several views' `by_views`, their pixels pooled."""
    out = {}
    for b in VIEW_BINS:
        fr = [x[b][0] for x in bins]
        se = sum(f * e for f, e in ((x[b][0], x[b][1]) for x in bins) if e is not None)
        n = sum(fr)
        out[b] = {
            "frac": round(n / len(bins), 3),
            "psnr": round(float(-10 * np.log10(max(se / n, 1e-12))), 2) if n > 0 else None,
        }
    return out


def psnr_np(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float | None:
    if not m.any():
        return None
    return float(10 * np.log10(1.0 / max(float(((a[m] - b[m]) ** 2).mean()), 1e-12)))


def matched_gain(render: np.ndarray, photo: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """[3] the per-channel gain that maps the render best onto the photo (least squares) over the
    left half of the image (its unmasked pixels)."""
    half = render.shape[1] // 2
    a, b = render[:, :half].reshape(-1, 3), photo[:, :half].reshape(-1, 3)
    if mask is not None:
        keep = mask[:, :half].reshape(-1) > 0
        a, b = a[keep], b[keep]
    return (a * b).sum(0) / np.maximum((a * a).sum(0), 1e-12)


def psnr_matched(render: np.ndarray, photo: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """PSNR of the right half of the image after `matched_gain` (fitted on the left half): a
    held-out view's score without its exposure, which nothing in training tells (renders carry
    the photos' mean exposure; each photo has its own). Two renders of the same view compare by
    their detail here, where the plain PSNR moves by dB with a few % of brightness."""
    half = render.shape[1] // 2
    gain = matched_gain(render, photo, mask)
    m = np.ones(render.shape[:2], bool)[:, half:] if mask is None else mask[:, half:] > 0
    return psnr_np(np.clip(render[:, half:] * gain, 0, 1), photo[:, half:], m)


def exposure_matched(render: np.ndarray, photo: np.ndarray) -> dict:
    """How much of a held-out view's error is its exposure? NeRF-W's test protocol cut down to
    exposure: the per-channel gain that maps the render best onto the photo's left half (least
    squares) is applied to the right half, which is scored with and without it (`psnr_matched`)."""
    half = render.shape[1] // 2
    every = np.ones(render.shape[:2], bool)[:, half:]
    return {
        "gain": [round(float(x), 3) for x in matched_gain(render, photo)],
        "psnr_right": round(psnr_np(render[:, half:], photo[:, half:], every), 2),
        "psnr_right_matched": round(psnr_matched(render, photo), 2),
    }
