"""Ground control points in OpenDroneMap's `gcp_list.txt`: the first line is the CRS
(`EPSG:2180`, a proj string, or ODM's `WGS84 UTM 32N`), then one observation per line,
`geo_x geo_y geo_z im_x im_y image_name [gcp_name]`, pixels in the image as stored (x right, y
down, (0, 0) the top-left corner of the top-left pixel, as COLMAP's keypoints). Lines of one
point share its name, or, without names, its coordinates."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import InputError


class GcpError(InputError):
    """A gcp_list.txt that cannot be used; the message names the file and line."""


@dataclass
class Gcp:
    name: str
    xyz: np.ndarray  # in the file's CRS
    images: list[str] = field(default_factory=list)
    pixels: list[tuple[float, float]] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)


_UTM = re.compile(r"^WGS84\s+UTM\s+(\d{1,2})\s*([NS])$", re.I)


def crs_text(first: str) -> str:
    """ODM's CRS line as pyproj reads it."""
    m = _UTM.match(first.strip())
    if m:
        zone, hemi = int(m.group(1)), m.group(2).upper()
        return f"EPSG:{(32600 if hemi == 'N' else 32700) + zone}"
    return first.strip()


def read_gcps(path: str | Path) -> tuple[str, list[Gcp]]:
    """(CRS, points in file order). GcpError naming the file and line for what cannot be read."""
    from core.geodesy import GeodesyError, crs_of

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise GcpError(f"{path}: cannot read the GCP file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise GcpError(f"{path}: not a text file") from None
    lines = [(i + 1, l.split("#")[0].strip()) for i, l in enumerate(text.splitlines())]
    lines = [(n, l) for n, l in lines if l]
    if not lines:
        raise GcpError(f"{path}: empty; the first line must name the CRS (e.g. EPSG:32615)")
    crs = crs_text(lines[0][1])
    try:
        crs_of(crs)
    except GeodesyError as e:
        raise GcpError(f"{path}:{lines[0][0]}: the first line must name the CRS: {e}") from None
    pts: dict = {}
    for n, l in lines[1:]:
        parts = l.split()
        if len(parts) < 6:
            raise GcpError(f"{path}:{n}: expected 'geo_x geo_y geo_z im_x im_y image_name [gcp_name]', got {l!r}")
        try:
            vals = [float(x) for x in parts[:5]]
        except ValueError:
            raise GcpError(f"{path}:{n}: the first five fields must be numbers, got {' '.join(parts[:5])!r}") from None
        if not np.isfinite(vals).all():
            raise GcpError(f"{path}:{n}: non-finite coordinates {' '.join(parts[:5])!r}")
        key = parts[6] if len(parts) > 6 else "{:.4f} {:.4f} {:.4f}".format(*vals[:3])
        g = pts.setdefault(key, Gcp(parts[6] if len(parts) > 6 else f"gcp{len(pts) + 1}", np.array(vals[:3])))
        if not np.allclose(g.xyz, vals[:3], atol=1e-6, rtol=0):
            raise GcpError(f"{path}:{n}: GCP {key!r} has other coordinates than on line {g.lines[0]}")
        g.images.append(parts[5])
        g.pixels.append((vals[3], vals[4]))
        g.lines.append(n)
    if not pts:
        raise GcpError(f"{path}: no GCP observations after the CRS line")
    return crs, list(pts.values())


def write_gcps(path: str | Path, crs: str, gcps: list[Gcp]) -> None:
    """gcp_list.txt in ODM's format (atomically)."""
    from core.atomic import write_text

    rows = [crs]
    for g in gcps:
        for im, (u, v) in zip(g.images, g.pixels):
            rows.append(f"{g.xyz[0]:.4f} {g.xyz[1]:.4f} {g.xyz[2]:.4f} {u:.4f} {v:.4f} {im} {g.name}")
    write_text(Path(path), "\n".join(rows) + "\n", durable=False)
