"""Where each photo was taken, from what the camera wrote: EXIF GPS latitude, longitude and
altitude, and DJI's XMP altitudes where present.

EXIF altitude is above mean sea level on most cameras (GPSAltitudeRef 0), and on DJI drones
often poor; DJI also writes `drone-dji:RelativeAltitude` (barometric, from the take-off point,
consistent from photo to photo) and `AbsoluteAltitude`. Where both are there, a photo's height is
its relative altitude plus the flight's median offset to the absolute one: the spread of the
barometer with the datum of the GPS. Without a geoid model (none is downloaded) heights are
taken as recorded; a constant offset moves the origin's height, not distances or the level."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

GPS_IFD = 0x8825
_XMP = re.compile(rb'drone-dji:(AbsoluteAltitude|RelativeAltitude)\s*=\s*"([+-]?[0-9.]+)"')


@dataclass
class Fix:
    """One photo's recorded position: degrees, metres (None where the photo has no altitude)."""

    lat: float
    lon: float
    alt: Optional[float]
    rel_alt: Optional[float] = None  # DJI barometric altitude over the take-off point
    abs_alt: Optional[float] = None  # DJI absolute altitude


def _deg(v) -> Optional[float]:
    try:
        if isinstance(v, (tuple, list)):
            d = [float(x) for x in v] + [0.0, 0.0]
            return d[0] + d[1] / 60 + d[2] / 3600
        return float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None


def _ref(v) -> str:
    return (v.decode(errors="ignore") if isinstance(v, bytes) else str(v or "")).strip("\x00 ").upper()


def read_fix(path: str | Path) -> Optional[Fix]:
    """The photo's GPS fix, or None when it records none (no EXIF, no GPS, an unreadable file, a
    position of exactly 0, 0, which receivers write before they have one)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            g = im.getexif().get_ifd(GPS_IFD)
    except Exception:  # not an image PIL reads: no position (the photo itself is checked elsewhere)
        return None
    lat, lon = _deg(g.get(2)), _deg(g.get(4))
    if lat is None or lon is None or not (np.isfinite(lat) and np.isfinite(lon)) or (lat == 0 and lon == 0):
        return None
    lat = -lat if _ref(g.get(1)) == "S" else lat
    lon = -lon if _ref(g.get(3)) == "W" else lon
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        return None
    alt = _deg(g.get(6))
    if alt is not None:
        ref = g.get(5)
        below = (ref[:1] == b"\x01") if isinstance(ref, bytes) else ref == 1
        alt = -alt if below else alt
        alt = alt if np.isfinite(alt) else None
    fix = Fix(lat, lon, alt)
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 17)  # XMP sits in the first APP segments
        for key, val in _XMP.findall(head):
            setattr(fix, "abs_alt" if key == b"AbsoluteAltitude" else "rel_alt", float(val))
    except (OSError, ValueError):
        pass
    return fix


def positions(paths: Sequence[str | Path]) -> tuple[np.ndarray, np.ndarray, str]:
    """([n,3] latitude, longitude, height with NaN rows for photos without a fix, [n] bool has a
    height, the source of the heights: 'dji-relative', 'exif' or 'none')."""
    fixes = [read_fix(p) for p in paths]
    out = np.full((len(paths), 3), np.nan)
    for i, f in enumerate(fixes):
        if f is not None:
            out[i, :2] = f.lat, f.lon
    have = [f for f in fixes if f is not None]
    if have and all(f.rel_alt is not None for f in have):
        absolute = [f.abs_alt if f.abs_alt is not None else f.alt for f in have]
        off = np.nanmedian([a - f.rel_alt for a, f in zip(absolute, have) if a is not None] or [0.0])
        for i, f in enumerate(fixes):
            if f is not None:
                out[i, 2] = f.rel_alt + off
        source = "dji-relative"
    else:
        for i, f in enumerate(fixes):
            if f is not None and f.alt is not None:
                out[i, 2] = f.alt
        source = "exif" if np.isfinite(out[:, 2]).any() else "none"
    return out, np.isfinite(out[:, 2]), source


def gps_exif(lat: float, lon: float, alt: float) -> dict:
    """The EXIF GPS IFD of a position, as PIL writes it (for synthetic surveys and test data)."""

    def dms(x):
        x = abs(x)
        d = int(x)
        m = int((x - d) * 60)
        return (float(d), float(m), round((x - d - m / 60) * 3600, 6))

    return {
        0: b"\x02\x03\x00\x00",
        1: "N" if lat >= 0 else "S",
        2: dms(lat),
        3: "E" if lon >= 0 else "W",
        4: dms(lon),
        5: b"\x00" if alt >= 0 else b"\x01",
        6: round(abs(alt), 4),
    }


def insert_exif(data: bytes, exif) -> bytes:
    """A JPEG's bytes with `exif` (a PIL `Image.Exif`) as an APP1 segment after its JFIF header,
    replacing any EXIF segment it had: its pixels stay byte for byte what they were."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG")
    payload = exif.tobytes()
    pos, segs = 2, []
    while data[pos : pos + 1] == b"\xff" and data[pos + 1] not in (0xDA, 0xD9):  # headers up to the scan
        n = int.from_bytes(data[pos + 2 : pos + 4], "big")
        segs.append(data[pos : pos + 2 + n])
        pos += 2 + n
    keep = [s for s in segs if not (s[1] == 0xE1 and s[4:10] == b"Exif\x00\x00")]
    app0 = [s for s in keep if s[1] == 0xE0]
    rest = [s for s in keep if s[1] != 0xE0]
    app1 = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
    return data[:2] + b"".join(app0) + app1 + b"".join(rest) + data[pos:]
