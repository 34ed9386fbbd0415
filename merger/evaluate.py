"""Evaluation: test-view renders (appearance off) with PSNR / SSIM, mesh precision / recall /
F-score / Chamfer against a ground-truth mesh (CityGaussian V2 protocol), overall and for walls
and for roofs + ground apart, and a seam metric."""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import torch

from planner.align import apply
from worker.device import image_to, mask_to
from worker.losses import psnr, ssim
from worker.views import level_fn, load_block_model, plan_views, render_view


def sample_mesh(mesh, n: int, seed: int = 0, faces: bool = False):
    """n points uniform over the surface (area-weighted); with `faces`, also each one's triangle."""
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    if len(F) == 0:
        return (np.zeros((0, 3)), np.zeros(0, np.int64)) if faces else np.zeros((0, 3))
    a = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    rng = np.random.default_rng(seed)
    t = rng.choice(len(F), n, p=a / a.sum())
    b = rng.dirichlet([1, 1, 1], n)
    p = (V[F[t]] * b[:, :, None]).sum(1)
    return (p, t) if faces else p


# a face is a wall when its normal is within 20 degrees of horizontal, a roof or ground within
# 25 degrees of vertical (the frame's z is up: the plan's aligned frame)
WALL_MAX_NZ, FLAT_MIN_NZ = float(np.sin(np.radians(20))), float(np.cos(np.radians(25)))


def face_classes(mesh) -> np.ndarray:
    """Per triangle: 0 wall, 1 roof / ground, 2 slope (neither)."""
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    nz = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-300)
    return np.where(nz <= WALL_MAX_NZ, 0, np.where(nz >= FLAT_MIN_NZ, 1, 2))


def _closest_face(mesh, pts: np.ndarray) -> np.ndarray:
    import open3d as o3d

    if len(pts) == 0:
        return np.zeros(0, np.int64)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return rs.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))["primitive_ids"].numpy().astype(np.int64)


def _dist_to_mesh(mesh, pts: np.ndarray) -> np.ndarray:
    import open3d as o3d

    if len(pts) == 0 or len(mesh.triangles) == 0:
        return np.full(len(pts), np.inf)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return rs.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


def mean_nn_spacing(pts: np.ndarray) -> float:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return float(np.mean(np.asarray(pc.compute_nearest_neighbor_distance())))


def visible_from(mesh, pts: np.ndarray, cams) -> np.ndarray:
    """Which points some camera sees (in front, inside the image, first hit along its ray):
    ground truth that no camera observed cannot be reconstructed and is not scored."""
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    vis = np.zeros(len(pts), bool)
    for K, vm, w, h in cams:
        Xc = pts @ vm[:3, :3].T + vm[:3, 3]
        z = Xc[:, 2]
        uv = (Xc @ K.T)[:, :2] / np.maximum(z, 1e-9)[:, None]
        cand = (~vis) & (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        if not cand.any():
            continue
        c = -vm[:3, :3].T @ vm[:3, 3]
        d = pts[cand] - c
        dist = np.linalg.norm(d, axis=1)
        rays = np.concatenate([np.broadcast_to(c, d.shape), d / dist[:, None]], 1).astype(np.float32)
        th = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        idx = np.where(cand)[0]
        vis[idx[np.abs(th - dist) < 2e-3 * dist + 1e-3]] = True
    return vis


def _prf(d_pg: np.ndarray, d_gp: np.ndarray, t: float) -> tuple:
    """(precision, recall, F-score) at tolerance `t`; None where a side has no samples."""
    P = float((d_pg < t).mean()) if len(d_pg) else None
    R = float((d_gp < t).mean()) if len(d_gp) else None
    F = (2 * P * R / (P + R) if P + R > 0 else 0.0) if P is not None and R is not None else None
    return P, R, F


GSD_TOLERANCES = (0.25, 0.5, 1.0)  # mesh tolerances in nadir GSDs, as surveys are judged


def mesh_metrics(
    mesh, gt, region_lo: np.ndarray, region_hi: np.ndarray, n: int = 100000, seed: int = 0, cams=None, gsd=None
) -> dict:
    """Both meshes in the same frame; GT samples are cropped to the observed region (box) and,
    given `cams` [(K, viewmat, w, h)], to what the cameras see; predicted samples to the box.
    `gsd` (the nadir GSD, same units): precision / recall / F-score also at 0.25, 0.5 and 1 GSD."""
    g, gf = sample_mesh(gt, n * 4, seed, faces=True)
    inside = np.all((g >= region_lo) & (g <= region_hi), 1)
    g, gf = g[inside], gf[inside]
    if cams is not None:
        vis = visible_from(gt, g, cams)
        g, gf = g[vis], gf[vis]
    g, gf = g[:n], gf[:n]
    p = sample_mesh(mesh, n, seed + 1)
    p = p[np.all((p >= region_lo) & (p <= region_hi), 1)]
    d_pg = _dist_to_mesh(gt, p)  # precision: predicted -> GT
    d_gp = _dist_to_mesh(mesh, g)  # recall: GT -> predicted
    extent = float(np.linalg.norm(g.max(0) - g.min(0))) if len(g) else 0.0
    tau = 1.5 * mean_nn_spacing(g) if len(g) > 1 else 0.0
    med = lambda d: float(np.median(d)) if len(d) and np.isfinite(d).any() else None
    out = {
        "tau": tau,
        "chamfer": float((d_pg.mean() + d_gp.mean()) / 2) if len(p) and len(g) and len(mesh.triangles) else None,
        "n_gt": int(len(g)),
        "n_pred": int(len(p)),
        # the median distance of the prediction to the GT (accuracy) and of the GT to it (completeness)
        "accuracy_median": med(d_pg),
        "completeness_median": med(d_gp),
    }
    levels = [("tau", tau), ("0.5pct", 0.005 * extent), ("1pct", 0.01 * extent)]
    if gsd is not None:
        out["gsd"] = float(gsd)
        levels += [(f"{k:g}gsd", k * gsd) for k in GSD_TOLERANCES]
    for name, t in levels:
        P, R, F = _prf(d_pg, d_gp, t)
        out[f"precision@{name}"], out[f"recall@{name}"] = P or 0.0, R or 0.0
        out[f"fscore@{name}"] = F or 0.0
        out[f"threshold@{name}"] = t
    # walls and roofs / ground apart: recall over the GT samples of the class, precision over the
    # predicted samples whose nearest GT face is of the class
    cls = face_classes(gt)
    g_cls, p_cls = cls[gf], cls[_closest_face(gt, p)] if len(p) else np.zeros(0, np.int64)
    for k, name in ((0, "walls"), (1, "flat")):
        gm, pm = g_cls == k, p_cls == k
        for lv, t in [levels[0], *levels[3:]]:
            P, R, F = _prf(d_pg[pm], d_gp[gm], t)
            out[f"recall@{lv}_{name}"], out[f"precision@{lv}_{name}"], out[f"fscore@{lv}_{name}"] = R, P, F
        out[f"accuracy_median_{name}"], out[f"completeness_median_{name}"] = med(d_pg[pm]), med(d_gp[gm])
        out[f"n_gt_{name}"] = int(gm.sum())
    return out


def image_metrics(render: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
    """PSNR and SSIM, over the unmasked pixels when the photo has a mask, and the PSNR without
    the photo's own exposure (`merger.photo_metrics.psnr_matched`: right half, left half's gain)."""
    from .photo_metrics import psnr_matched

    np_ = lambda t: t.detach().float().cpu().numpy()  # noqa: E731
    return {
        "psnr": psnr(render, gt, mask),
        "ssim": float(ssim(render.clamp(0, 1), gt, mask)),
        "psnr_matched": psnr_matched(np_(render), np_(gt), None if mask is None else np_(mask)[..., 0]),
    }


def border_distance(xy: np.ndarray, plan) -> np.ndarray:
    """Distance of ground points to the nearest inner cell border."""
    d = np.full(len(xy), np.inf)
    for b in plan.blocks:
        for ax in (0, 1):
            for v in (b.bounds.min[ax], b.bounds.max[ax]):
                if v is not None:
                    d = np.minimum(d, np.abs(xy[:, ax] - v))
    return d


def geometry_errors(out, gt_depth: np.ndarray, gt_normal: np.ndarray) -> dict:
    """Median absolute depth error and median normal angle (degrees) of a render against
    ray-cast ground truth, over pixels that both cover."""
    d = out.depth[..., 0].detach().cpu().numpy()
    n = out.normal.detach().cpu().numpy()
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    m = (gt_depth > 0) & (out.alpha[..., 0].detach().cpu().numpy() > 0.5) & (d > 0)
    if not m.any():
        return {"depth_abs": None, "normal_deg": None, "coverage": 0.0}
    ang = np.degrees(np.arccos(np.clip((n[m] * gt_normal[m]).sum(-1), -1, 1)))
    return {
        "depth_abs": float(np.median(np.abs(d[m] - gt_depth[m]))),
        "normal_deg": float(np.median(ang)),
        "coverage": float(m.mean()),
    }


def write_render(dst: Path, image: torch.Tensor) -> None:
    """A render [H, W, 3] in [0, 1] as an 8-bit PNG (folders made as needed)."""
    import cv2

    img = (image.clamp(0, 1).cpu().numpy()[:, :, ::-1] * 255 + 0.5).astype(np.uint8)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(dst), img):
        raise OSError(errno.EIO, "OpenCV could not write the render (disk full or not writable?)", str(dst))


def test_view_metrics(merged, scene, views, dev, renders: Path) -> dict:
    """{image name: PSNR / SSIM} of the merged model's render of each held-out view against its
    photo (masked pixels left out), each render written under `renders` at the image's own
    relative path (sub/a.jpg -> sub/a.png: two images with one file name keep one render each)."""
    per = {}
    for v in views:
        out = merged.render(v)
        name = scene.cameras[v.index].name
        per[name] = image_metrics(
            out.image, image_to(scene.image_u8(v.index), dev), mask_to(scene.mask_u8(v.index), dev)
        )
        write_render(renders / Path(name).with_suffix(".png"), out.image)
    return per


def ply_metrics(path: Path, scene, indices, dev, response=None, world=None) -> dict:
    """Test views of the exported PLY through a plain 3DGS render (world frame, SH colour, no
    decoder): what a splat viewer shows with its background set to the one the file names,
    scored like the model (at each photo's exposure: the file holds the survey's). `world`: the
    4x4 SfM -> file frame (`Plan.world`) when the file is georeferenced."""
    from worker.tone import Tone, expose

    from .export import render_splats
    from .ply import read_ply, to_world

    g = read_ply(path)
    if world is not None:  # the file is in the outputs' frame: back into the cameras'
        g = to_world(g, np.linalg.inv(world))
    tone = None if response is None else Tone(response, dev)
    out = {}
    for i in indices:
        c = scene.cameras[i]
        img = expose(
            render_splats(g, c.viewmat, c.K, c.width, c.height, dev, g["background"]).image, scene.gain(i), tone
        )
        out[c.name] = image_metrics(img, image_to(scene.image_u8(i), dev), mask_to(scene.mask_u8(i), dev))
    return out


def mean_of(per: dict, key: str) -> float | None:
    """The mean of `key` over the views that have it (None: none has)."""
    vals = [x[key] for x in per.values() if x.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def seam_metrics(per: dict, views, plan) -> dict:
    """Test PSNR of the views near a cell border (within 15 % of a cell's width) and of the rest:
    a seam between blocks shows as border views scoring lower."""
    bd = border_distance(np.stack([v.center[:2].cpu().numpy() for v in views]), plan)
    widths = [
        abs(b.bounds.max[0] - b.bounds.min[0])
        for b in plan.blocks
        if b.bounds.max[0] is not None and b.bounds.min[0] is not None
    ]
    cell = np.median(widths or [np.inf])
    near = bd < max(0.15 * cell, 1e-9) if np.isfinite(cell) else bd < np.percentile(bd, 30)
    ps = np.array([x["psnr"] for x in per.values()])
    return {
        "border_psnr": float(ps[near].mean()) if near.any() else None,
        "interior_psnr": float(ps[~near].mean()) if (~near).any() else None,
        "border_views": int(near.sum()),
    }


def block_own_psnrs(run_dir: Path, cfg, plan, scene, views, merged, dev, blocks=None) -> list[tuple[str, float]]:
    """[(test view name, PSNR)] of the test views rendered by the block that owns them (its core
    camera), before the prune, over the merged model's background; `blocks`: only these ids."""
    own = []
    for b in plan.blocks:
        if blocks is not None and b.id not in blocks:
            continue
        vs = [v for v in views if scene.cameras[v.index].name in set(b.core_cameras)]
        if not vs or not (run_dir / "blocks" / str(b.id) / "ckpt.pt").is_file():
            continue
        bm, _ = load_block_model(run_dir / "blocks" / str(b.id), cfg, dev)
        with torch.no_grad():
            for v in vs:
                _, o = render_view(bm, v, level_fn(plan.lv()), background=merged.background_for(v))
                m = image_metrics(o.image, image_to(scene.image_u8(v.index), dev), mask_to(scene.mask_u8(v.index), dev))
                own.append((scene.cameras[v.index].name, m["psnr"]))
    return own


def block_own_summary(own: list[tuple[str, float]], per: dict) -> dict:
    """What the merge costs (`merged_minus_block_psnr`: the merged model's PSNR on the views of
    `block_own_psnrs` less the owning block's); {} when no block has a test view."""
    if not own:
        return {}
    return {
        "block_own_psnr": float(np.mean([p for _, p in own])),
        "merged_minus_block_psnr": float(np.mean([per[n]["psnr"] - p for n, p in own])),
    }


def block_own_metrics(run_dir: Path, cfg, plan, scene, views, merged, per: dict, dev) -> dict:
    """`block_own_summary` of `block_own_psnrs` of every block."""
    return block_own_summary(block_own_psnrs(run_dir, cfg, plan, scene, views, merged, dev), per)


def survey_box(plan, scene) -> tuple[np.ndarray, np.ndarray]:
    """The survey area in the aligned frame: the 1-99 % box of the SfM points cut to the ground
    box of the camera centres (the edges are seen only at grazing angles), unbounded in height."""
    pts = apply(plan.T, scene.points)
    cc = apply(plan.T, np.stack([c.center for c in scene.cameras]))
    lo = np.maximum(np.quantile(pts, 0.01, 0), cc.min(0))
    hi = np.minimum(np.quantile(pts, 0.99, 0), cc.max(0))
    lo[2], hi[2] = -np.inf, np.inf
    return lo, hi


def gt_mesh_metrics(gt_path: Path, mesh_path: Path, plan, scene) -> dict:
    """`mesh_metrics` of the mesh against the ground truth, in the aligned frame, inside the
    survey area and the ground truth's extent, over the ground truth some camera sees; with
    tolerances in the survey's nadir GSD (training-frame units)."""
    import open3d as o3d

    from planner.gsd import nadir_gsd

    from .mesh import camera_tuples

    gt = o3d.io.read_triangle_mesh(str(gt_path))
    if len(gt.triangles) == 0:
        raise ValueError(f"{gt_path}: ground-truth mesh has no triangles")
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    gt.transform(plan.T)
    mesh.transform(plan.aligned_from_out())  # the mesh is in the outputs' frame
    lo, hi = survey_box(plan, scene)
    # and to the ground truth's extent: a reconstruction past it is not wrong, only unscored
    V = np.asarray(gt.vertices)
    lo, hi = np.maximum(lo, V.min(0)), np.minimum(hi, V.max(0))
    cams = camera_tuples(plan_views(scene, plan, range(len(scene.cameras))))
    out = mesh_metrics(mesh, gt, lo, hi, cams=cams, gsd=nadir_gsd(scene, plan))
    out["crop"] = "the survey area and the ground truth's extent, the ground truth that a camera sees"
    out["metre"] = plan.metre  # the training frame's units per metre (1 without a georeference)
    return out
