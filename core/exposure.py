"""Each photo's exposure, from what the camera wrote in its EXIF when it took it, and how the
camera's tone curve turns an exposure into pixel values.

A drone's camera sets its exposure per photo: on Brighton Beach the exposure time runs from 1/546
to 1/279 s, and photos over the dark forest are exposed longest. The same ground then comes out up
to 2x brighter in one photo than in its neighbour, and the pixel values follow the ratio of the
recorded exposures (slope 0.96-1.05 per channel over 82 overlapping pairs). Learned per-photo gains
cannot untangle that from the scene's colours where each place is seen by photos of one strip
(their exposure becomes the place's colour), and a held-out photo's exposure is known to nothing
learned. The EXIF says it: renders of a photo's view are moved to its exposure over the survey's
median (`relative_exposures`), so the scene is learned at one exposure and shown at each photo's.
How far a value moves depends on the value: the camera's tone curve compresses highlights
(`Response`, fitted once per survey from the SfM tracks, `response_from_tracks`)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

EXIF_IFD = 0x8769
EXPOSURE_TIME, F_NUMBER, ISO = 0x829A, 0x829D, 0x8827


def exif_exposure(path: str | Path) -> tuple[Optional[float], Optional[float], Optional[float]]:
    """(exposure time s, f-number, ISO) as the photo's EXIF records them; None for each one it
    lacks (no EXIF, an unreadable file, a format without it)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            ex = im.getexif().get_ifd(EXIF_IFD)
    except Exception:  # not an image PIL reads: no exposure, the photo itself is checked elsewhere
        return None, None, None

    def num(tag):
        v = ex.get(tag)
        if isinstance(v, (tuple, list)):
            v = v[0] if v else None
        try:
            v = float(v) if v is not None else None
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return v if v is not None and np.isfinite(v) and v > 0 else None

    return num(EXPOSURE_TIME), num(F_NUMBER), num(ISO)


def relative_exposures(paths: Sequence[str | Path]) -> np.ndarray:
    """[n] float64: each photo's exposure (time x ISO / f-number^2) over the median of all. A
    factor counts only when every photo records it (a set where some photos lack the ISO still
    compares their times). All 1 when some photo has no exposure time: with it unknown for one
    photo, the others' would not be comparable with it (a warning names that photo); silently
    when none has one (renders, PNGs, photos whose EXIF was stripped)."""
    n = len(paths)
    if n == 0:
        return np.ones(0)
    rec = np.array([exif_exposure(p) for p in paths], dtype=float)  # [n,3], nan where missing
    have = np.isfinite(rec)
    if not have[:, 0].any():
        return np.ones(n)
    if not have[:, 0].all():
        first = Path(paths[int(np.argmin(have[:, 0]))]).name
        warnings.warn(
            f"{first}: no EXIF exposure time while {int(have[:, 0].sum())} of {n} photos have one; "
            "photo exposures are not used (scene.exposure)",
            stacklevel=2,
        )
        return np.ones(n)
    e = rec[:, 0].copy()
    if have[:, 2].all():
        e *= rec[:, 2]
    if have[:, 1].all():
        e /= rec[:, 1] ** 2
    return e / float(np.median(e))


# where the camera's response is pinned: brightness at the survey's exposure, 0-1 (log-spaced at
# the dark end, where a factor of exposure moves few pixel values)
LEVELS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def _interp(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Piecewise-linear through (xp, fp), continued straight past both ends (np.interp holds
    the end values, which would clip bright renders)."""
    k = np.clip(np.searchsorted(xp, x), 1, len(xp) - 1)
    x0, x1, f0, f1 = xp[k - 1], xp[k], fp[k - 1], fp[k]
    return f0 + (x - x0) * (f1 - f0) / (x1 - x0)


@dataclass(frozen=True)
class Response:
    """The camera's tone response around the survey's exposure: how far a photo's exposure moves
    each pixel value. A straight line (one factor per photo) would move every value by the
    exposure ratio; a camera's tone curve compresses its highlights (on Brighton Beach a value
    of 0.7 moves 0.55x as far as the exposure, a value of 0.15 0.9-1.2x), so a straight line
    makes the grass of an under-exposed strip too bright. `slope[c, k]` is d log(value) /
    d log(exposure) at brightness LEVELS[k] of channel c; `log_exposure` integrates its inverse,
    so a value maps to an exposure and back exactly (`at_exposure`, `to_median`)."""

    slope: np.ndarray  # [3, K]
    pairs: int = 0  # the SfM observation pairs it was fitted on

    @property
    def log_levels(self) -> np.ndarray:
        return np.log(np.asarray(LEVELS))

    @property
    def log_exposure(self) -> np.ndarray:
        """[3, K] log exposure reaching each knot's value (0 at a value of 1): the trapezoid
        integral of 1 / slope over log value."""
        inv = 1.0 / np.asarray(self.slope, dtype=np.float64)
        steps = np.diff(self.log_levels) * (inv[:, 1:] + inv[:, :-1]) / 2
        return np.concatenate([np.zeros((3, 1)), np.cumsum(steps, 1)], 1) - steps.sum(1, keepdims=True)

    def _move(self, img: np.ndarray, log_gain: float) -> np.ndarray:
        x, u = self.log_levels, self.log_exposure
        lv = np.log(np.clip(img, 1e-4, None))
        out = np.empty(np.shape(img), dtype=np.float64)
        for c in range(3):
            out[..., c] = _interp(_interp(lv[..., c], x, u[c]) + log_gain, u[c], x)
        return np.exp(out)

    def at_exposure(self, img: np.ndarray, gain: float) -> np.ndarray:
        """Values at the survey's exposure [..., 3] as a photo exposed `gain` x longer shows them."""
        return np.asarray(img, dtype=np.float64) if gain == 1.0 else self._move(img, float(np.log(gain)))

    def to_median(self, img: np.ndarray, gain: float) -> np.ndarray:
        """The inverse: a photo's values [..., 3] at the survey's exposure."""
        return np.asarray(img, dtype=np.float64) if gain == 1.0 else self._move(img, -float(np.log(gain)))

    def describe(self) -> str:
        s = self.slope.mean(0)
        at = lambda v: float(np.interp(np.log(v), self.log_levels, s))
        return (
            f"camera response from {self.pairs:,} SfM observation pairs: a value of 0.1 / 0.4 / 0.8 changes "
            f"by the exposure ratio to the power {at(0.1):.2f} / {at(0.4):.2f} / {at(0.8):.2f}"
        )


def fit_response(
    a: np.ndarray,
    b: np.ndarray,
    log_ratio: np.ndarray,
    sigma: float = 0.1,
    prior: float = 0.5,
    smooth: float = 0.2,
    min_pairs: int = 200,
) -> Optional[Response]:
    """The response (`Response`) from pairs of one surface point's values in two photos: a, b
    [N,3] in 0-1 and the log of their exposures' ratio [N]. Per channel and knot, least squares
    on log(a / b) = slope(at their geometric mean) x log_ratio (the values' noise is on the left,
    so the slope is not biased towards 0), Huber-weighted (occlusions, specular water), with a
    Gaussian prior of width `prior` around 1 and second differences of width `smooth`: a knot
    the pairs do not reach stays a straight line. None with fewer than `min_pairs` usable pairs
    (too little exposure spread to tell a curve from noise): photos then scale by one factor."""
    a, b, d = np.asarray(a, np.float64), np.asarray(b, np.float64), np.asarray(log_ratio, np.float64)
    x = np.log(np.asarray(LEVELS))
    K = len(x)
    slope = np.ones((3, K))
    used = 0
    D2 = np.diff(np.eye(K), 2, axis=0)
    for c in range(3):
        ok = (a[:, c] > 0.01) & (b[:, c] > 0.01) & (a[:, c] < 0.98) & (b[:, c] < 0.98) & (np.abs(d) > 0.02)
        if ok.sum() < min_pairs:
            return None
        used = max(used, int(ok.sum()))
        y = np.log(a[ok, c] / b[ok, c])
        m = np.clip((np.log(a[ok, c]) + np.log(b[ok, c])) / 2, x[0], x[-1])
        k = np.clip(np.searchsorted(x, m), 1, K - 1)
        t = (m - x[k - 1]) / (x[k] - x[k - 1])
        A = np.zeros((len(y), K))
        A[np.arange(len(y)), k - 1] = (1 - t) * d[ok]
        A[np.arange(len(y)), k] = t * d[ok]
        w = np.ones(len(y))
        for _ in range(5):  # Huber IRLS
            Aw = A * (w / sigma**2)[:, None]
            H = A.T @ Aw + np.eye(K) / prior**2 + D2.T @ D2 / smooth**2
            s = np.linalg.solve(H, Aw.T @ y + np.ones(K) / prior**2)
            r = np.abs(y - A @ s)
            w = np.where(r <= 1.5 * sigma, 1.0, 1.5 * sigma / np.maximum(r, 1e-12))
        slope[c] = np.clip(s, 0.3, 2.0)
    return Response(slope, used)


def response_from_tracks(scene, exclude=(), max_photos: int = 96, window: int = 8) -> Optional[Response]:
    """`fit_response` on the SfM tracks: every pair of photos observing one point, at the
    point's 5x5-pixel mean colour in each photo, the held-out photos (`exclude`) left out. Over
    `max_photos` photos, runs of `window` consecutive ones (in name order: neighbours in a
    flight) spread evenly over the survey, so the cost stays one pass over ~100 photos."""

    n = len(scene.cameras)
    held = set(exclude)
    keep = [i for i in range(n) if i not in held]
    if len(keep) > max_photos:
        starts = np.linspace(0, len(keep) - window, max_photos // window).round().astype(int)
        keep = sorted({keep[s + j] for s in starts for j in range(window)})
    gains = np.array([scene.gain(i) for i in range(n)])
    if not keep or np.all(gains[keep] == gains[keep[0]]) or scene.track_cams is None or not len(scene.track_cams):
        return None
    got = track_colours(scene, keep)
    if got is None:
        return None
    cols, pts, cams = got
    starts = np.flatnonzero(np.r_[True, pts[1:] != pts[:-1]])
    ends = np.r_[starts[1:], len(pts)]
    ia, ib = [], []
    for s, e in zip(starts, ends):  # every pair within a track
        if e - s > 1:
            u, v = np.triu_indices(e - s, 1)
            ia.append(s + u)
            ib.append(s + v)
    if not ia:
        return None
    ia, ib = np.concatenate(ia), np.concatenate(ib)
    return fit_response(cols[ia], cols[ib], np.log(gains[cams[ia]] / gains[cams[ib]]))


def track_colours(scene, photos) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every SfM observation by `photos`: its 5x5-pixel mean colour [n, 3], point and photo,
    sorted by point (a track's observations side by side); None when they observe nothing."""
    import cv2

    pid = np.repeat(np.arange(len(scene.points)), np.diff(scene.track_offsets))
    obs = np.nonzero(np.isin(scene.track_cams, list(photos)))[0]
    obs = obs[np.argsort(scene.track_cams[obs], kind="stable")]  # grouped by photo, one pass
    cut = np.flatnonzero(np.diff(scene.track_cams[obs])) + 1
    cols, pts, cams = [], [], []
    for sel in np.split(obs, cut) if len(obs) else []:
        i = int(scene.track_cams[sel[0]])
        c = scene.cameras[i]
        img = cv2.blur(scene.image(i), (5, 5))
        xy = np.clip(scene.track_xy[sel].round().astype(int), 0, [c.width - 1, c.height - 1])
        cols.append(img[xy[:, 1], xy[:, 0]])
        pts.append(pid[sel])
        cams.append(np.full(len(sel), i))
    if not cols:
        return None
    cols, pts, cams = np.concatenate(cols), np.concatenate(pts), np.concatenate(cams)
    order = np.argsort(pts, kind="stable")
    return cols[order], pts[order], cams[order]


def through(r: Response):
    """A response's move of a value from one photo's exposure (`gi`) to another's (`gt`)."""
    return lambda c, gi, gt: r.at_exposure(r.to_median(c, gi), gt)


def response_errors(scene, held_out, moves: dict, min_log_ratio: float = 0.1) -> dict:
    """How well ways of moving a value to another exposure predict the held-out photos:
    {name: [n] |log| errors} over each (held-out, training) observation pair of an SfM point
    exposed at least `min_log_ratio` apart, `moves[name](value, gain_from, gain_to)` (e.g.
    `through(response)`, or `c * gt / gi`) against the held-out photo's value in 0.02-0.97."""
    held = set(held_out)
    errs: dict = {k: [] for k in moves}
    got = track_colours(scene, range(len(scene.cameras)))
    if got is None:
        return {k: np.zeros(0) for k in moves}
    cols, pts, cams = got
    starts = np.flatnonzero(np.r_[True, pts[1:] != pts[:-1]])
    for s, e in zip(starts, np.r_[starts[1:], len(pts)]):
        obs = {int(i): v for i, v in zip(cams[s:e], cols[s:e])}
        for t in held & set(obs):
            for i in set(obs) - held:
                gt, gi = scene.gain(t), scene.gain(i)
                if abs(np.log(gt / gi)) < min_log_ratio or not ((obs[t] > 0.02) & (obs[t] < 0.97)).all():
                    continue
                c = np.clip(obs[i], 0.02, 0.97)
                for k, move in moves.items():
                    errs[k].append(np.abs(np.log(move(c, gi, gt) / obs[t])))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in errs.items()}


def at_median(img: np.ndarray, gain: float, response: Optional[Response] = None) -> np.ndarray:
    """A photo's values [..., 3] (exposed `gain` x the survey's median) at the survey's exposure:
    through the camera's `response`, or divided by the gain (None). What the scene is learned
    at, so the backdrop and the background colour match the model's colours."""
    if gain == 1.0:
        return img
    return img / gain if response is None else response.to_median(img, gain).astype(np.asarray(img).dtype)
