"""The georeference: a similarity from the SfM model's arbitrary frame into east-north-up metres
at a WGS84 origin, from the photos' GPS or from ground control points.

GPS (`fit_gps`): camera centres against their EXIF fixes, two fits, both robust to bad fixes
(least median of squares, then Tukey-weighted least squares, `core.similarity`):
- full: a 3D similarity, up from the GPS heights;
- level: the scene's up axis kept (the ground plane and the nadir viewing directions, as the
  planner finds it), scale, heading and position from the horizontal fixes alone, heights by the
  median offset.
GPS heights are often the worst part (a 2014 survey camera: altitudes spread over 114 m on a
flight at constant altitude, which tilts a full fit by 44 degrees). The full fit is kept only
when its heights agree with themselves (vertical residual within 3x the horizontal and 3 m) and
it tilts the scene by under 10 degrees from the scene's own up; otherwise the level fit, with a
warning. GCPs (`fit_gcps`): each point triangulated from its pixels with the SfM cameras, a 3D
similarity to its surveyed position, and with 4 or more the leave-one-out error of each point
(a surveyor's checkpoint error)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal, Optional

import numpy as np
from pydantic import BaseModel

from core.errors import InputError
from core.geodesy import Origin, enu_from_lla, lla_from_crs, lla_from_enu
from core.similarity import apply_sim, matrix, robust_umeyama, umeyama

log = logging.getLogger(__name__)
WARN_RMS_M = 3.0  # a residual above this is worth a warning: the outputs are that far off the map
MAX_TILT_DEG = 10.0


class GeorefError(InputError):
    """A georeference asked for that the inputs cannot give; names the key or file."""


class OriginModel(BaseModel):
    lat: float
    lon: float
    height: float  # WGS84 ellipsoidal metres, as the fixes record it (`core.gps`)


class SimModel(BaseModel):
    scale: float
    rotation: list[list[float]]  # 3x3
    translation: list[float]


class Checkpoint(BaseModel):
    name: str
    horizontal_m: float
    vertical_m: float


class Georef(BaseModel):
    """`RUN/plan/georef.json`: world = east, north, up metres at `origin` =
    scale * rotation @ sfm + translation."""

    origin: OriginModel
    sfm_to_world: SimModel
    rms_m: float  # residual over the fixes or GCPs used, in metres
    rms_horizontal_m: float
    rms_vertical_m: float
    source: Literal["gps", "gcp"]
    used: int  # fixes or GCPs the fit kept
    of: int  # fixes or GCPs there were
    up: Literal["gps", "scene", "gcp"]  # where the vertical came from
    heights: str = ""  # 'exif', 'dji-relative' (core.gps) or 'gcp'
    crs: Optional[str] = None  # the GCPs' CRS
    checkpoints: list[Checkpoint] = []  # leave-one-out errors of the GCPs (4 or more)
    warning: Optional[str] = None

    @property
    def M(self) -> np.ndarray:
        """4x4 SfM -> world similarity."""
        s = self.sfm_to_world
        return matrix((s.scale, np.asarray(s.rotation), np.asarray(s.translation)))

    @property
    def scale(self) -> float:
        """Metres per SfM unit."""
        return self.sfm_to_world.scale

    @property
    def origin_(self) -> Origin:
        return Origin(self.origin.lat, self.origin.lon, self.origin.height)

    def up_sfm(self) -> np.ndarray:
        """The world's up axis in the SfM frame."""
        return np.asarray(self.sfm_to_world.rotation)[2]

    def line(self) -> str:
        """One line for validate, inspect and plan."""
        what = "photos with GPS" if self.source == "gps" else "GCPs"
        up = {"gps": "up from GPS", "scene": "up from the scene (GPS heights not used)", "gcp": "up from the GCPs"}
        s = (
            f"georeference: {self.source}, {self.used} of {self.of} {what}, residual RMS {self.rms_m:.2f} m "
            f"({self.rms_horizontal_m:.2f} m horizontal, {self.rms_vertical_m:.2f} m vertical), "
            f"{self.scale:.4g} m per SfM unit, {up[self.up]}; origin {self.origin.lat:.6f}, {self.origin.lon:.6f}"
        )
        if self.checkpoints:
            e = np.array([[c.horizontal_m, c.vertical_m] for c in self.checkpoints])
            s += f"; leave-one-out checkpoint RMS {np.sqrt((e**2).sum(1).mean()):.3f} m"
        return s + (f"\nwarning: {self.warning}" if self.warning else "")


def _level(up: np.ndarray) -> np.ndarray:
    """A rotation taking `up` to +z (rows: new axes)."""
    from .align import _rotation_to

    return _rotation_to(up)


def _residuals(sim, src, dst, w=None) -> tuple[float, float, float]:
    r = apply_sim(sim, src) - dst
    if w is not None:
        r = r[w]
    h = float(np.sqrt((r[:, :2] ** 2).sum(1).mean())) if len(r) else 0.0
    v = float(np.sqrt((r[:, 2] ** 2).mean())) if len(r) else 0.0
    return float(np.hypot(h, v)), h, v


def _tilt_deg(R: np.ndarray, up: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.asarray(R)[2] @ up, -1, 1))))


def _level_fit(C: np.ndarray, E: np.ndarray, up: np.ndarray, seed: int):
    """Scene up kept: 2D similarity on the levelled horizontal coordinates, heights by the median."""
    L = C @ _level(up).T
    (s, R2, t2), inl = robust_umeyama(L[:, :2], E[:, :2], seed=seed)
    R = np.eye(3)
    R[:2, :2] = R2
    tz = float(np.median(E[inl, 2] - s * L[inl, 2]))
    R3 = R @ _level(up)
    return (s, R3, np.r_[t2, tz]), inl


def fit_gps(
    centers: np.ndarray,
    lla: np.ndarray,
    have_height: np.ndarray,
    up_scene: np.ndarray,
    heights: str,
    ground: Optional[np.ndarray] = None,
    seed: int = 0,
) -> Georef:
    """The GPS georeference of cameras at SfM `centers` [n,3] with fixes `lla` [n,3] (NaN rows:
    no fix; heights where `have_height`). `up_scene`: the scene's own up axis (SfM frame);
    `ground`: an SfM point on the ground (the sparse points' median), where the origin goes
    (else under the cameras' median fix)."""
    ok = np.isfinite(lla[:, :2]).all(1)
    n_fix = int(ok.sum())
    if n_fix < 3:
        raise GeorefError(f"scene.georef: {n_fix} photo(s) with an EXIF GPS position; a georeference needs 3")
    hh = have_height[ok]
    C, F = centers[ok], lla[ok].copy()
    if not hh.all():  # a fix without altitude: the level fit, which does not need them
        F[~hh, 2] = np.nanmedian(F[hh, 2]) if hh.any() else 0.0
    spread = np.linalg.svd(C - C.mean(0), compute_uv=False)
    if spread[0] <= 1e-9 * (np.abs(C).max() + 1):
        raise GeorefError("scene.georef: every camera with a GPS position is at one place; nothing to fit a scale to")
    origin, first = Origin(float(np.median(F[:, 0])), float(np.median(F[:, 1])), float(np.median(F[:, 2]))), True
    for _ in range(2):  # the second pass puts the origin on the ground, in the survey's middle
        E = enu_from_lla(F[:, 0], F[:, 1], F[:, 2], origin)
        level, lin = _level_fit(C, E, up_scene, seed)
        choice, inl, up, warn = level, lin, "scene", None
        _, lh, _ = _residuals(level, C, E, lin)
        collinear = spread[1] < 0.05 * spread[0]
        if hh.all() and not collinear:
            full, fin = robust_umeyama(C, E, seed=seed)
            _, fh, fv = _residuals(full, C, E, fin)
            tilt = _tilt_deg(full[1], up_scene)
            if fv <= max(3 * fh, 3.0) and tilt <= MAX_TILT_DEG:
                choice, inl, up = full, fin, "gps"
            else:
                vspread = float(np.ptp(F[:, 2]))
                warn = (
                    f"GPS heights disagree with the photos ({fv:.1f} m vertical residual of a 3D fit that tilts "
                    f"the scene {tilt:.0f} deg; heights spread over {vspread:.0f} m): kept the scene's up axis, "
                    "scale and position from the horizontal fixes"
                )
        elif not hh.all():
            warn = f"{int((~hh).sum())} photo(s) record no GPS altitude: kept the scene's up axis"
        elif collinear:
            warn = "the cameras with GPS lie on one line: kept the scene's up axis (a 3D fit would roll around it)"
        if not first:
            break
        first = False
        at = apply_sim(choice, ground[None] if ground is not None else np.median(C, 0)[None])[0]
        if ground is None:
            at[2] = float(np.median(E[:, 2]))
        g = lla_from_enu(at[None], origin)[0]
        origin = Origin(float(g[0]), float(g[1]), float(g[2]))
    rms, h, v = _residuals(choice, C, E, inl)
    off = h if up == "scene" else rms  # with the scene's up, the heights' residual is the fixes' noise
    if off > WARN_RMS_M:
        bad = f"the GPS residual is {off:.1f} m RMS: outputs are placed on the map only that well"
        warn = bad if warn is None else f"{warn}; {bad}"
    return _georef(
        origin, choice, (rms, h, v), source="gps", used=int(inl.sum()), of=n_fix, up=up, heights=heights, warning=warn
    )


def triangulate(Ps: list[np.ndarray], uv: np.ndarray) -> np.ndarray:
    """A point from its pixels `uv` [k,2] in cameras with 3x4 projections `Ps` (linear DLT on
    normalised rows)."""
    A = []
    for P, (u, v) in zip(Ps, uv):
        for row in (u * P[2] - P[0], v * P[2] - P[1]):
            A.append(row / np.linalg.norm(row[:3]))
    _, _, vt = np.linalg.svd(np.asarray(A))
    X = vt[-1]
    return X[:3] / X[3]


def gcp_points(scene, gcps, path: Path) -> tuple[list, np.ndarray]:
    """(GCPs seen by two or more registered photos, their triangulated SfM positions [g,3])."""
    kept, X = [], []
    for g in gcps:
        Ps, uv = [], []
        for im, (u, v), line in zip(g.images, g.pixels, g.lines):
            try:
                c = scene.cameras[scene.camera_index(im)]
            except KeyError:
                raise GeorefError(
                    f"{path}:{line}: image {im!r} is not a registered image of the COLMAP model"
                ) from None
            w0, h0 = c.source_size or (c.width, c.height)
            if not (0 <= u <= w0 and 0 <= v <= h0):
                raise GeorefError(f"{path}:{line}: pixel ({u:g}, {v:g}) lies outside {im!r}, {w0} x {h0} as stored")
            xy = np.array([[u, v]], float)
            if c.undistort is not None:
                xy = c.undistort.points(xy)
            xy = xy[0] * np.array([c.width / w0, c.height / h0])
            Ps.append(c.K @ np.c_[c.R, c.t])
            uv.append(xy)
        if len(Ps) < 2:
            log.warning("%s: GCP %s is in %d photo; it needs 2 to be placed, left out", path, g.name, len(Ps))
            continue
        kept.append(g)
        X.append(triangulate(Ps, np.asarray(uv)))
    return kept, np.asarray(X).reshape(-1, 3)


def fit_gcps(scene, path: Path) -> Georef:
    """The GCP georeference from `path` (ODM's gcp_list.txt, `core.gcp`)."""
    from core.gcp import read_gcps

    crs, gcps = read_gcps(path)
    kept, X = gcp_points(scene, gcps, path)
    if len(kept) < 3:
        raise GeorefError(
            f"{path}: {len(kept)} GCP(s) seen in two or more photos (of {len(gcps)}); a georeference needs 3"
        )
    lla = lla_from_crs(np.stack([g.xyz for g in kept]), crs)
    origin = Origin(float(np.mean(lla[:, 0])), float(np.mean(lla[:, 1])), float(np.mean(lla[:, 2])))
    E = enu_from_lla(lla[:, 0], lla[:, 1], lla[:, 2], origin)
    if np.linalg.svd(X - X.mean(0), compute_uv=False)[1] < 1e-6 * (np.abs(X - X.mean(0)).max() + 1e-12):
        raise GeorefError(f"{path}: the GCPs lie on one line; they fix no rotation around it")
    sim = umeyama(X, E)
    rms, h, v = _residuals(sim, X, E)
    checks = []
    if len(kept) >= 4:
        for k in range(len(kept)):
            others = np.arange(len(kept)) != k
            r = apply_sim(umeyama(X[others], E[others]), X[k : k + 1])[0] - E[k]
            checks.append(
                Checkpoint(name=kept[k].name, horizontal_m=float(np.hypot(*r[:2])), vertical_m=float(abs(r[2])))
            )
    warn = (
        f"the GCP residual is {rms:.2f} m RMS: check the points' pixels and coordinates" if rms > WARN_RMS_M else None
    )
    return _georef(
        origin, sim, (rms, h, v), source="gcp", used=len(kept), of=len(gcps), up="gcp", heights="gcp", crs=crs,
        checkpoints=checks, warning=warn,
    )  # fmt: skip


def _georef(origin: Origin, sim, residuals: tuple[float, float, float], **fields) -> Georef:
    """A Georef of the similarity `sim` (s, R, t) to ENU at `origin` with its residual RMS
    (all, horizontal, vertical) and the rest of `fields`."""
    s, R, t = sim
    rms, h, v = residuals
    return Georef(
        origin=OriginModel(lat=origin.lat, lon=origin.lon, height=origin.height),
        sfm_to_world=SimModel(scale=s, rotation=np.asarray(R).tolist(), translation=np.asarray(t).tolist()),
        rms_m=rms,
        rms_horizontal_m=h,
        rms_vertical_m=v,
        **fields,
    )


def scene_up(scene, pcfg, seed: int = 0) -> np.ndarray:
    """The up axis the planner would find without a georeference (`planner.align`)."""
    from .align import estimate_up

    if pcfg.up is not None:
        u = np.asarray(pcfg.up, float)
        return u / np.linalg.norm(u)
    centers = np.stack([c.center for c in scene.cameras])
    forwards = np.stack([c.forward for c in scene.cameras])
    return estimate_up(scene.points, centers, forwards, seed)


def georeference(scene, cfg) -> Optional[Georef]:
    """The run's georeference by `scene.georef`: 'gcp' from `scene.gcps`, 'gps' from the photos'
    EXIF, 'auto' GCPs when given, else GPS when 3 or more photos record it, else none; 'off' none."""
    from core.gps import positions

    mode, gcps = cfg.scene.georef, cfg.scene.gcps
    if mode == "off":
        return None
    if mode == "gcp" or (mode == "auto" and gcps is not None):
        if gcps is None:
            raise GeorefError("scene.georef: 'gcp' needs scene.gcps, a gcp_list.txt")
        return fit_gcps(scene, Path(gcps))
    lla, have_h, heights = positions([c.image_path for c in scene.cameras])
    n = int(np.isfinite(lla[:, 0]).sum())
    if n < 3:
        if mode == "gps":
            raise GeorefError(
                f"scene.georef: 'gps' but {n} of {len(scene.cameras)} photos in {cfg.scene.images} record a GPS position"
            )
        return None
    centers = np.stack([c.center for c in scene.cameras])
    ground = np.median(scene.points, 0) if len(scene.points) else None
    return fit_gps(centers, lla, have_h, scene_up(scene, cfg.partition, cfg.seed), heights, ground, cfg.seed)
