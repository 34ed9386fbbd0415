"""Each photo's exposure, from what the camera wrote in its EXIF when it took it.

A drone's camera sets its exposure per photo: on Brighton Beach the exposure time runs from 1/546
to 1/279 s, and photos over the dark forest are exposed longest. The same ground then comes out up
to 2x brighter in one photo than in its neighbour, and the pixel values follow the ratio of the
recorded exposures (slope 0.96-1.05 per channel over 82 overlapping pairs). Learned per-photo gains
cannot untangle that from the scene's colours where each place is seen by photos of one strip
(their exposure becomes the place's colour), and a held-out photo's exposure is known to nothing
learned. The EXIF says it: renders of a photo's view are multiplied by its exposure over the
survey's median (`relative_exposures`), so the scene is learned at one exposure and shown at
each photo's."""
from __future__ import annotations

import warnings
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
    except Exception:           # not an image PIL reads: no exposure, the photo itself is checked elsewhere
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
    rec = np.array([exif_exposure(p) for p in paths], dtype=float)        # [n,3], nan where missing
    have = np.isfinite(rec)
    if not have[:, 0].any():
        return np.ones(n)
    if not have[:, 0].all():
        first = Path(paths[int(np.argmin(have[:, 0]))]).name
        warnings.warn(f"{first}: no EXIF exposure time while {int(have[:, 0].sum())} of {n} photos have one; "
                      "photo exposures are not used (scene.exposure)", stacklevel=2)
        return np.ones(n)
    e = rec[:, 0].copy()
    if have[:, 2].all():
        e *= rec[:, 2]
    if have[:, 1].all():
        e /= rec[:, 1] ** 2
    return e / float(np.median(e))
