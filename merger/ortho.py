"""The orthophoto and the elevation model a mapping engineer hands on: the merged Gaussians
rendered straight down by an orthographic camera (EWA with the orthographic Jacobian,
`worker.render.rasterize(ortho=True)`), tile by tile so memory stays bounded at any extent,
into Cloud-Optimised GeoTIFFs: `ortho.tif` (RGB + alpha) and `dsm.tif` (float32 heights from
the planar depth, nodata where no Gaussian covers).

The raster lies in a projected CRS (`crs`, default the UTM zone of the georeference's origin):
splat positions go there through PROJ's exact conversion, orientations and sizes through the
local similarity (`core.geodesy.local_similarity`, UTM's convergence and scale factor). Heights
are the WGS84 heights of the georeference (EXIF altitudes as recorded, `core.gps`). A run
without a georeference renders in the plan's aligned frame (z up, the SfM model's units) and
writes its rasters without a CRS, with a warning."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

log = logging.getLogger(__name__)
NODATA = -9999.0
TILE_PX = 1024
COVERED = 0.5  # alpha above which a pixel is the model's (DSM defined, ortho opaque)


@dataclass
class Raster:
    """A north-up grid: pixel (col, row)'s top-left corner is (x0 + col gsd, y1 - row gsd)."""

    x0: float
    y1: float
    gsd: float
    width: int
    height: int
    crs: Optional[str]
    units: str  # 'm' in a CRS, 'SfM units' otherwise

    @property
    def transform(self):
        from rasterio.transform import from_origin

        return from_origin(self.x0, self.y1, self.gsd, self.gsd)


def splats_in_frame(ply: Path, plan, crs: Optional[str]) -> tuple[dict, Optional[str], str]:
    """The PLY's splats in the raster's frame (x east, y north, z up) with colours for a view
    straight down: (splats, CRS or None, units). Positions stay float64 (a UTM northing needs it);
    the rest are float32 tensors."""
    from .crs import splats_to_crs, target_crs
    from .ply import read_ply, to_world
    from .sh import eval_sh

    g = read_ply(ply)
    sh = g["sh"]  # on the PLY's directions: evaluated for straight down there
    if plan.georef is not None:
        crs = target_crs(plan, crs)
        g = splats_to_crs(g, plan, crs)
        down, units = np.array([0.0, 0.0, -1.0]), "m"  # ENU's
    else:
        if crs is not None:
            target_crs(plan, crs)  # says why not
        g = to_world(g, plan.aligned_from_out())
        down, units = -plan.T[2, :3], "SfM units"  # the plan's, in the PLY's (SfM) frame
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    colors = eval_sh(t(sh), t(np.broadcast_to(down, (len(sh), 3)).copy())).clamp(0, 1)
    off = np.floor(np.median(g["means"][:, :2], 0)) if len(g["means"]) else np.zeros(2)  # float32 keeps mm near it
    return (
        {
            "means": g["means"],
            "offset": off,
            "quats": t(g["quats"]),
            "scales": t(g["scales"]),
            "opacities": t(g["opacities"]),
            "colors": colors,
        },
        crs,
        units,
    )


def raster_for(points_xy: np.ndarray, gsd: float, crs: Optional[str], units: str, margin: float = 0.05) -> Raster:
    """The grid over the 1-99 % box of `points_xy` (the survey's SfM points) widened by `margin`,
    snapped to whole pixels of `gsd`."""
    lo, hi = np.quantile(points_xy, 0.01, 0), np.quantile(points_xy, 0.99, 0)
    pad = (hi - lo) * margin
    lo, hi = lo - pad, hi + pad
    x0, y0 = math.floor(lo[0] / gsd) * gsd, math.floor(lo[1] / gsd) * gsd
    x1, y1 = math.ceil(hi[0] / gsd) * gsd, math.ceil(hi[1] / gsd) * gsd
    return Raster(x0, y1, gsd, max(1, round((x1 - x0) / gsd)), max(1, round((y1 - y0) / gsd)), crs, units)


def footprints(s: dict, gsd: float) -> tuple[np.ndarray, np.ndarray]:
    """(xy in the offset frame [N,2], reach [N]) of every splat: what a tile selects by. Made
    once per raster and kept in `s` (each tile would otherwise redo it over all splats)."""
    if s.get("_footprints", (None,))[0] != gsd:
        from worker.render.rasterize import EPS2D

        # the rasterizer's footprint: 3.33 sigma of the splat blurred by EPS2D pixels^2, whole pixels
        sig = s["scales"].max(1).values.numpy().astype(np.float64)
        reach = 3.4 * np.sqrt(sig**2 + EPS2D * gsd**2) + 2 * gsd
        s["_footprints"] = (gsd, s["means"][:, :2] - s["offset"], reach)
    return s["_footprints"][1], s["_footprints"][2]


def render_tile(s: dict, r: Raster, col: int, row: int, w: int, h: int, device="cpu"):
    """(premultiplied RGB [h,w,3], alpha [h,w], height [h,w] or NODATA) of one tile."""
    from worker.render import rasterize

    gsd = r.gsd
    ox, oy = s["offset"]
    tx0, ty1 = r.x0 + col * gsd - ox, r.y1 - row * gsd - oy  # the tile's top-left, offset frame
    tx1, ty0 = tx0 + w * gsd, ty1 - h * gsd
    xy, reach = footprints(s, gsd)
    sel = np.nonzero(
        (xy[:, 0] + reach > tx0) & (xy[:, 0] - reach < tx1) & (xy[:, 1] + reach > ty0) & (xy[:, 1] - reach < ty1)
    )[0]
    rgb, alpha, height = (
        np.zeros((h, w, 3), np.float32),
        np.zeros((h, w), np.float32),
        np.full((h, w), NODATA, np.float32),
    )
    if len(sel) == 0:
        return rgb, alpha, height
    z = s["means"][sel, 2]
    top = float(z.max() + reach[sel].max() + 1.0)  # the camera above everything it sees
    means = torch.as_tensor(np.c_[xy[sel], z - top], dtype=torch.float32)  # z relative to the camera
    # camera: x east, y south (rows down), z down; pixel u = x_cam / gsd
    f32 = torch.float32
    view = torch.tensor([[1.0, 0, 0, -float(tx0)], [0, -1.0, 0, float(ty1)], [0, 0, -1.0, 0], [0, 0, 0, 1]], dtype=f32)
    K = torch.tensor([[1.0 / gsd, 0, 0], [0, 1.0 / gsd, 0], [0, 0, 1.0]], dtype=f32)
    dev = torch.device(device)
    out = rasterize(
        means.to(dev),
        s["quats"][sel].to(dev),
        s["scales"][sel].to(dev),
        s["opacities"][sel].to(dev),
        s["colors"][sel].to(dev),
        view.to(dev),
        K.to(dev),
        w,
        h,
        near=1e-3,
        planar=True,
        ortho=True,
    )
    a = out.alpha[..., 0].cpu().numpy()
    depth = out.depth[..., 0].cpu().numpy()
    ok = (a >= COVERED) & (depth > 0)
    height[ok] = (top - depth[ok]).astype(np.float32)
    return out.image.cpu().numpy(), a, height


def write_ortho(
    ply: Path,
    plan,
    points_world: np.ndarray,
    out_dir: Path,
    gsd: float,
    crs: Optional[str] = None,
    tile_px: int = TILE_PX,
    device="cpu",
    progress: Optional[Callable] = None,
) -> dict:
    """Render `ply` (merged/gaussians.ply) to `out_dir`/ortho.tif and dsm.tif (COGs, each written
    atomically) and a preview picture of both; `points_world` (the SfM points in the PLY's
    frame) set the extent. Returns what was written."""
    import rasterio
    from rasterio.shutil import copy as rio_copy
    from rasterio.windows import Window

    from core.atomic import atomic_path, write_json

    s, crs, units = splats_in_frame(ply, plan, crs)
    if plan.georef is not None:
        from .crs import enu_to_crs

        pts = enu_to_crs(points_world, plan, crs)
    else:
        A = plan.aligned_from_out()
        pts = points_world @ A[:3, :3].T + A[:3, 3]
    r = raster_for(pts[:, :2], gsd, crs, units)
    # the SfM points' pixels: the DSM is checked against their heights tile by tile
    pc = np.floor((pts[:, 0] - r.x0) / gsd).astype(np.int64)
    pr = np.floor((r.y1 - pts[:, 1]) / gsd).astype(np.int64)
    dz = []
    out_dir.mkdir(parents=True, exist_ok=True)
    cols, rows = range(0, r.width, tile_px), range(0, r.height, tile_px)
    n_tiles, done = len(cols) * len(rows), 0
    prof = dict(
        driver="GTiff",
        width=r.width,
        height=r.height,
        transform=r.transform,
        tiled=True,
        blockxsize=256,
        blockysize=256,
        compress="deflate",
    )
    if crs is not None:
        prof["crs"] = crs
    tmp_o, tmp_d = out_dir / ".ortho.build.tif", out_dir / ".dsm.build.tif"
    preview_side = 1024
    step = max(1, math.ceil(max(r.width, r.height) / preview_side))
    prev_rgb = np.zeros((math.ceil(r.height / step), math.ceil(r.width / step), 4), np.uint8)
    prev_h = np.full(prev_rgb.shape[:2], np.nan, np.float32)
    covered = 0
    hs = []
    try:
        with (
            rasterio.open(tmp_o, "w", count=4, dtype="uint8", photometric="RGB", **prof) as fo,
            rasterio.open(tmp_d, "w", count=1, dtype="float32", nodata=NODATA, **prof) as fd,
        ):
            fo.colorinterp = [
                rasterio.enums.ColorInterp.red,
                rasterio.enums.ColorInterp.green,
                rasterio.enums.ColorInterp.blue,
                rasterio.enums.ColorInterp.alpha,
            ]
            for row in rows:
                for col in cols:
                    w, h = min(tile_px, r.width - col), min(tile_px, r.height - row)
                    rgb, a, height = render_tile(s, r, col, row, w, h, device)
                    colour = np.where(a[..., None] > 1e-6, rgb / np.maximum(a[..., None], 1e-6), 0.0)
                    rgba = np.concatenate([colour, a[..., None]], -1)
                    u8 = (np.clip(rgba, 0, 1) * 255 + 0.5).astype(np.uint8)
                    win = Window(col, row, w, h)
                    fo.write(np.moveaxis(u8, -1, 0), window=win)
                    fd.write(height[None], window=win)
                    ok = height != NODATA
                    covered += int(ok.sum())
                    inside = np.nonzero((pc >= col) & (pc < col + w) & (pr >= row) & (pr < row + h))[0]
                    hp = height[pr[inside] - row, pc[inside] - col]
                    dz.append((hp - pts[inside, 2])[hp != NODATA])
                    if ok.any():
                        hs.append(height[ok][:: max(1, ok.sum() // 20000)])
                    o_r, o_c = -(-row // step), -(-col // step)
                    sub = u8[(o_r * step - row) :: step, (o_c * step - col) :: step]
                    prev_rgb[o_r : o_r + sub.shape[0], o_c : o_c + sub.shape[1]] = sub
                    hsub = np.where(ok, height, np.nan)[(o_r * step - row) :: step, (o_c * step - col) :: step]
                    prev_h[o_r : o_r + hsub.shape[0], o_c : o_c + hsub.shape[1]] = hsub
                    done += 1
                    if progress:
                        progress(done, n_tiles)
        for tmp, name in ((tmp_o, "ortho.tif"), (tmp_d, "dsm.tif")):
            with atomic_path(out_dir / name, durable=True) as dst:
                rio_copy(str(tmp), str(dst), driver="COG", compress="deflate", overview_resampling="average")
    finally:
        for tmp in (tmp_o, tmp_d):
            tmp.unlink(missing_ok=True)
    preview = out_dir / "ortho_dsm.jpg"
    _preview(preview, prev_rgb, prev_h, "m" if units == "m" else "")
    allh = np.concatenate(hs) if hs else np.zeros(0)
    dz = np.concatenate(dz) if dz else np.zeros(0)
    info = {
        "ortho": str(out_dir / "ortho.tif"),
        "dsm": str(out_dir / "dsm.tif"),
        "preview": str(preview),
        "crs": crs,
        "units": units,
        "gsd": gsd,
        "size": [r.width, r.height],
        "bounds": [r.x0, r.y1 - r.height * gsd, r.x0 + r.width * gsd, r.y1],
        "covered": covered / max(1, r.width * r.height),
        "height_range": [float(allh.min()), float(allh.max())] if len(allh) else None,
        "splats": int(len(s["means"])),
        # DSM minus the SfM points' heights where both are: the points on walls lie below the
        # roof the DSM sees, so the median is the figure
        "dsm_vs_points": {
            "n": int(len(dz)),
            "median_abs": float(np.median(np.abs(dz))) if len(dz) else None,
            "median": float(np.median(dz)) if len(dz) else None,
        },
    }
    write_json(out_dir / "ortho.json", info)
    return info


def _preview(path: Path, rgba: np.ndarray, height: np.ndarray, units: str) -> None:
    """The orthophoto over white beside the DSM coloured by height (turbo, with its scale), one JPEG."""
    import cv2

    from core.atomic import write_bytes

    a = rgba[..., 3:4] / 255.0
    ortho = (rgba[..., :3] * a + 255 * (1 - a)).astype(np.uint8)
    ok = np.isfinite(height)
    lo, hi = (np.percentile(height[ok], 1), np.percentile(height[ok], 99)) if ok.any() else (0.0, 1.0)
    norm = np.clip((np.nan_to_num(height, nan=lo) - lo) / max(hi - lo, 1e-9), 0, 1)
    dsm = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1]
    dsm[~ok] = 255
    gap = np.full((ortho.shape[0], 8, 3), 255, np.uint8)
    pic = np.concatenate([ortho, gap, dsm], 1)
    # a colour bar under the DSM: its lowest and highest heights (1 and 99 %)
    W, bw = pic.shape[1], dsm.shape[1]
    bar = np.full((34, W, 3), 255, np.uint8)
    ramp = cv2.applyColorMap(np.linspace(0, 255, bw).astype(np.uint8)[None], cv2.COLORMAP_TURBO)[0, :, ::-1]
    bar[4:14, W - bw :] = ramp[None]
    for text, x in ((f"{lo:.1f} {units}", W - bw), (f"{hi:.1f} {units}", W - 8 - 9 * len(f"{hi:.1f} {units}"))):
        cv2.putText(bar, text, (max(0, x), 30), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    pic = np.concatenate([pic, bar], 0)
    ok_, buf = cv2.imencode(".jpg", pic[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])
    write_bytes(path, [buf.tobytes()], durable=False)


def nadir_gsd(scene, plan) -> float:
    """The survey's nadir GSD in the outputs' units (metres with a georeference)."""
    from planner.gsd import nadir_gsd as gsd

    return gsd(scene, plan) / plan.metre
