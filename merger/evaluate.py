"""Evaluation: test-view renders (appearance off) with PSNR / SSIM, mesh precision / recall /
F-score / Chamfer against a ground-truth mesh (CityGaussian V2 protocol), overall and for walls
and for roofs + ground apart, and a seam metric."""

from __future__ import annotations

import numpy as np
import torch

from worker.losses import psnr, ssim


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


def mesh_metrics(
    mesh, gt, region_lo: np.ndarray, region_hi: np.ndarray, n: int = 100000, seed: int = 0, cams=None
) -> dict:
    """Both meshes in the same frame; GT samples are cropped to the observed region (box) and,
    given `cams` [(K, viewmat, w, h)], to what the cameras see."""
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
    out = {
        "tau": tau,
        "chamfer": float((d_pg.mean() + d_gp.mean()) / 2) if len(p) and len(g) and len(mesh.triangles) else None,
        "n_gt": int(len(g)),
        "n_pred": int(len(p)),
    }
    for name, t in (("tau", tau), ("0.5pct", 0.005 * extent), ("1pct", 0.01 * extent)):
        P = float((d_pg < t).mean()) if len(p) else 0.0
        R = float((d_gp < t).mean()) if len(g) else 0.0
        out[f"precision@{name}"], out[f"recall@{name}"] = P, R
        out[f"fscore@{name}"] = 2 * P * R / (P + R) if P + R > 0 else 0.0
        out[f"threshold@{name}"] = t
    # walls and roofs / ground apart (at tau): recall over the GT samples of the class, precision
    # over the predicted samples whose nearest GT face is of the class
    cls = face_classes(gt)
    g_cls, p_cls = cls[gf], cls[_closest_face(gt, p)] if len(p) else np.zeros(0, np.int64)
    for k, name in ((0, "walls"), (1, "flat")):
        gm, pm = g_cls == k, p_cls == k
        R = float((d_gp[gm] < tau).mean()) if gm.any() else None
        P = float((d_pg[pm] < tau).mean()) if pm.any() else None
        out[f"recall@tau_{name}"], out[f"precision@tau_{name}"] = R, P
        out[f"fscore@tau_{name}"] = (
            2 * P * R / (P + R)
            if P is not None and R is not None and P + R > 0
            else (0.0 if P is not None and R is not None else None)
        )
        out[f"n_gt_{name}"] = int(gm.sum())
    return out


def image_metrics(render: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
    """PSNR and SSIM, over the unmasked pixels when the photo has a mask."""
    return {"psnr": psnr(render, gt, mask), "ssim": float(ssim(render.clamp(0, 1), gt, mask))}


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
