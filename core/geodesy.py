"""Geodesy through pyproj: WGS84 latitude, longitude and ellipsoidal height to a local
east-north-up frame in metres at an origin and back, and from there to any CRS pyproj knows.

Every conversion is PROJ's own (a `cart` + `topocentric` pipeline for ENU, `Transformer.from_crs`
for a CRS), so no ellipsoid formula is written here. Heights pass through a 2D projected CRS
unchanged (EPSG:32615 has no vertical axis: z stays the WGS84 height)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from core.errors import InputError

WGS84_3D = "EPSG:4979"  # geographic latitude, longitude, ellipsoidal height


class GeodesyError(InputError):
    """A CRS that pyproj does not know, or coordinates it cannot convert."""


@dataclass(frozen=True)
class Origin:
    """The ENU frame's origin: WGS84 degrees and ellipsoidal metres."""

    lat: float
    lon: float
    height: float


@lru_cache(maxsize=32)
def _enu(lat: float, lon: float, height: float):
    from pyproj import Transformer

    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat!r} +lon_0={lon!r} +h_0={height!r}"
    )


def enu_from_lla(lat, lon, h, origin: Origin) -> np.ndarray:
    """[N,3] east, north, up metres at `origin` of WGS84 points (degrees, ellipsoidal metres)."""
    e, n, u = _enu(origin.lat, origin.lon, origin.height).transform(
        np.asarray(lon, float), np.asarray(lat, float), np.asarray(h, float)
    )
    return np.stack([np.atleast_1d(e), np.atleast_1d(n), np.atleast_1d(u)], -1)


def lla_from_enu(enu: np.ndarray, origin: Origin) -> np.ndarray:
    """[N,3] latitude, longitude (degrees), ellipsoidal height of ENU points at `origin`."""
    enu = np.atleast_2d(np.asarray(enu, float))
    lon, lat, h = _enu(origin.lat, origin.lon, origin.height).transform(
        enu[:, 0], enu[:, 1], enu[:, 2], direction="INVERSE"
    )
    return np.stack([lat, lon, h], -1)


def crs_of(text: str):
    """A pyproj CRS from `EPSG:xxxx`, a WKT or a proj string; GeodesyError naming it otherwise."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        return CRS.from_user_input(text.strip())
    except CRSError as e:
        raise GeodesyError(f"{text.strip()!r} is not a coordinate reference system pyproj knows ({e})") from None


@lru_cache(maxsize=32)
def _to_wgs(crs_text: str):
    from pyproj import Transformer

    return Transformer.from_crs(crs_of(crs_text), WGS84_3D, always_xy=True)


@lru_cache(maxsize=32)
def _from_wgs(crs_text: str):
    from pyproj import Transformer

    return Transformer.from_crs(WGS84_3D, crs_of(crs_text), always_xy=True)


def _finite(a: np.ndarray, what: str) -> np.ndarray:
    if not np.isfinite(a).all():
        bad = int((~np.isfinite(a).all(-1)).sum())
        raise GeodesyError(f"{what}: {bad} point(s) cannot be converted (outside the CRS's area, or a missing grid)")
    return a


def lla_from_crs(xyz: np.ndarray, crs: str) -> np.ndarray:
    """[N,3] latitude, longitude, ellipsoidal height of points in `crs` (x, y as the CRS's
    easting and northing, or longitude and latitude; z the height)."""
    xyz = np.atleast_2d(np.asarray(xyz, float))
    lon, lat, h = _to_wgs(crs).transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    return _finite(np.stack([lat, lon, h], -1), f"{crs} to WGS84")


def crs_from_lla(lla: np.ndarray, crs: str) -> np.ndarray:
    """[N,3] x, y, z in `crs` of WGS84 points (latitude, longitude, height)."""
    lla = np.atleast_2d(np.asarray(lla, float))
    x, y, z = _from_wgs(crs).transform(lla[:, 1], lla[:, 0], lla[:, 2])
    return _finite(np.stack([x, y, z], -1), f"WGS84 to {crs}")


def utm_crs(lat: float, lon: float) -> str:
    """The WGS84 UTM zone of a place, as `EPSG:326xx` (north) or `EPSG:327xx` (south)."""
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info

    info = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    return f"EPSG:{info[0].code}"


def is_projected(crs: str) -> bool:
    """Whether a CRS has metric easting / northing axes (UTM, national grids)."""
    c = crs_of(crs)
    return bool(c.is_projected) and all((a.unit_name or "").startswith("met") for a in c.axis_info[:2])


def local_similarity(origin: Origin, crs: str, span: float = 100.0) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity that best maps ENU at `origin` into `crs` near the origin: (scale, 3x3
    rotation, translation) with crs ~ scale R enu + t, fitted to PROJ's exact conversion of a
    cross of points `span` metres out. Across a survey a projected CRS is this up to its
    distortion (UTM: below 1e-4 over tens of kilometres); orientations and sizes of what is put
    in a CRS (Gaussians) go through it, positions through the exact conversion."""
    from core.similarity import umeyama

    d = span
    enu = np.array(
        [[0, 0, 0], [d, 0, 0], [-d, 0, 0], [0, d, 0], [0, -d, 0], [0, 0, d], [d, d, d / 2], [-d, d, -d / 2]], float
    )
    xyz = crs_from_lla(lla_from_enu(enu, origin), crs)
    return umeyama(enu, xyz)


def ecef_from_enu(origin: Origin) -> np.ndarray:
    """4x4: east-north-up metres at `origin` -> WGS84 Earth-centred Earth-fixed metres (the
    frame 3D Tiles place a tileset in)."""
    from pyproj import Transformer

    x, y, z = Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84"
    ).transform(origin.lon, origin.lat, origin.height)
    la, lo = np.radians(origin.lat), np.radians(origin.lon)
    east = [-np.sin(lo), np.cos(lo), 0.0]
    north = [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)]
    up = [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]
    M = np.eye(4)
    M[:3, :3] = np.array([east, north, up]).T
    M[:3, 3] = [x, y, z]
    return M
