"""The built-in demo scene: a small synthetic district with exact ground truth.

A textured ground with buildings of different heights and shapes is ray-cast (Open3D) from an
aerial survey (a nadir grid plus an oblique ring). Images, a COLMAP model written with pycolmap
(exact poses, surface points with exact tracks), and the ground-truth mesh are written. Per-image
exposure differs and the whole world is tilted, so the up axis is not a coordinate axis."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass
class DemoSpec:
    seed: int = 0
    extent: float = 40.0  # ground square side (m)
    n_buildings: int = 9
    grid: int = 5  # nadir grid is grid x grid
    altitude: float = 28.0
    n_oblique: int = 12
    oblique_radius: float = 26.0
    oblique_altitude: float = 22.0
    width: int = 192
    height: int = 144
    focal: float = 150.0
    n_points: int = 30000
    exposure: float = 0.15  # +- relative gain per image
    tilt_deg: float = 17.0
    supersample: int = 2
    # the untilted frame is east-north-up metres at this WGS84 place; gcp_list.txt gives
    # `n_gcps` surface points in `gcp_crs` with their exact pixels (OpenDroneMap's format)
    geo_origin: tuple[float, float, float] = (50.0614, 19.9366, 250.0)
    gcp_crs: str = "EPSG:2180"
    n_gcps: int = 8
    # the district's shape (the defaults are the demo's; `CITY` is a second scene unlike it)
    building_heights: tuple[float, float] = (3.0, 12.0)
    street: float = 2.0  # the least gap between two buildings (m)
    slope: tuple[float, float] = (0.0, 0.0)  # the ground's gradient dz/dx, dz/dy


# a second synthetic scene the defaults were not tuned on (issue: mesh accuracy in GSDs): taller
# buildings on narrower streets, a sloping ground, 640x480 photos (GSD 8 cm)
CITY = dict(
    seed=5, extent=40.0, n_buildings=14, altitude=40.0, oblique_radius=34.0, oblique_altitude=30.0,
    width=640, height=480, focal=500.0, n_points=60000, supersample=1, building_heights=(8.0, 25.0),
    street=1.0, slope=(0.08, 0.03),
)  # fmt: skip


def _box(lo, hi):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(*(np.asarray(hi) - np.asarray(lo)))
    m.translate(lo)
    return m


def build_mesh(spec: DemoSpec):
    """Ground + buildings as one triangle mesh, plus a per-vertex object id (for texture)."""
    import open3d as o3d

    rng = np.random.default_rng(spec.seed)
    e = spec.extent / 2
    ground = o3d.geometry.TriangleMesh()
    n = 56  # ground reaches past every camera's view
    xs = np.linspace(-2.8 * e, 2.8 * e, n + 1)
    X, Y = np.meshgrid(xs, xs)
    Z = 0.4 * np.sin(X / 6.0) * np.cos(Y / 7.0) + spec.slope[0] * X + spec.slope[1] * Y  # gentle terrain
    ground.vertices = o3d.utility.Vector3dVector(np.stack([X, Y, Z], -1).reshape(-1, 3))
    tris = []
    for i in range(n):
        for j in range(n):
            a = i * (n + 1) + j
            tris += [[a, a + 1, a + n + 2], [a, a + n + 2, a + n + 1]]
    ground.triangles = o3d.utility.Vector3iVector(np.array(tris))
    parts = [ground]
    ids = [np.zeros(len(ground.vertices), int)]
    placed = []
    k = 0
    while len(placed) < spec.n_buildings and k < 500:
        k += 1
        c = rng.uniform(-e * 0.75, e * 0.75, 2)
        sx, sy = rng.uniform(3, 7, 2)
        if any(np.all(np.abs(c - p) < (np.array([sx, sy]) + s) / 2 + spec.street) for p, s in placed):
            continue
        # on a slope a building stands on its footprint's lowest corner (and reaches below it)
        z0 = spec.slope[0] * c[0] + spec.slope[1] * c[1]
        b = z0 - 0.5 - (abs(spec.slope[0]) * sx + abs(spec.slope[1]) * sy) / 2
        h = rng.uniform(*spec.building_heights) + z0
        shape = len(placed) % 3
        if shape == 0:  # box
            m = _box([c[0] - sx / 2, c[1] - sy / 2, b], [c[0] + sx / 2, c[1] + sy / 2, h])
        elif shape == 1:  # cylinder tower
            r = min(sx, sy) / 2
            m = o3d.geometry.TriangleMesh.create_cylinder(r, h - b, resolution=24, split=1)
            m.translate([c[0], c[1], (h + b) / 2])
        else:  # L-shaped block with two heights
            m = _box([c[0] - sx / 2, c[1] - sy / 2, b], [c[0] + sx / 2, c[1] - sy / 2 + 2.0, h])
            m += _box([c[0] - sx / 2, c[1] - sy / 2, b], [c[0] - sx / 2 + 2.0, c[1] + sy / 2, z0 + (h - z0) * 0.6])
        placed.append((c, np.array([sx, sy])))
        parts.append(m)
        ids.append(np.full(len(m.vertices), len(placed)))
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    mesh.compute_triangle_normals()
    return mesh, np.concatenate(ids), len(placed)


def texture(P: np.ndarray, N: np.ndarray, obj: np.ndarray, seed: int) -> np.ndarray:
    """Procedural albedo with multi-scale detail (matchable), times simple sun shading."""
    rng = np.random.default_rng(seed + 1)
    base = rng.uniform(0.25, 0.85, (64, 3))
    base[0] = [0.42, 0.55, 0.30]
    col = base[obj % 64]
    detail = np.zeros(len(P))
    for f, a in ((0.35, 0.5), (0.9, 0.3), (2.1, 0.2)):
        d = rng.normal(size=(3, 3))
        ph = rng.uniform(0, 2 * np.pi, 3)
        detail += a * np.sin(f * (P @ d[0]) + ph[0]) * np.cos(f * (P @ d[1]) + ph[1])
    # road grid on the ground
    road = (obj == 0) & ((np.abs(((P[:, 0] + 2) % 14) - 7) < 1.2) | (np.abs(((P[:, 1] + 5) % 14) - 7) < 1.2))
    col = np.where(road[:, None], np.array([0.35, 0.35, 0.38]), col)
    sun = np.array([0.4, 0.3, 0.87])
    sun /= np.linalg.norm(sun)
    shade = 0.6 + 0.4 * np.clip(N @ sun, 0, 1)
    out = col * (0.75 + 0.25 * detail[:, None]) * shade[:, None]
    return np.clip(out, 0, 1)


def shade_rays(rs, rays: np.ndarray, tri_n: np.ndarray, tri_obj: np.ndarray, seed: int) -> np.ndarray:
    """Colour [R,3] of rays [R,6] (origin, direction) cast into the scene: the surface texture
    where they hit, a flat grey sky where they do not."""
    import open3d as o3d

    hit = rs.cast_rays(o3d.core.Tensor(rays))
    th = hit["t_hit"].numpy()
    pid = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(th)
    P = rays[:, :3] + rays[:, 3:] * th[:, None]
    col = np.full((len(rays), 3), 0.6)
    col[ok] = texture(P[ok], tri_n[pid[ok]], tri_obj[pid[ok]], seed)
    return col


def survey_cameras(spec: DemoSpec):
    """Nadir grid + oblique ring, as (R world->cam, t) in the untilted frame."""

    def look_at(c, target, up=np.array([0, 1.0, 0])):
        f = target - c
        f /= np.linalg.norm(f)
        r = np.cross(f, up)
        if np.linalg.norm(r) < 1e-6:
            r = np.cross(f, np.array([1.0, 0, 0]))
        r /= np.linalg.norm(r)
        d = np.cross(f, r)
        R = np.stack([r, d, f])  # rows: x right, y down, z forward
        return R, -R @ c

    rng = np.random.default_rng(spec.seed + 2)
    cams = []
    e = spec.extent / 2 * 0.8
    for gy in np.linspace(-e, e, spec.grid):
        for gx in np.linspace(-e, e, spec.grid):
            c = np.array([gx, gy, spec.altitude]) + rng.normal(0, 0.3, 3)
            cams.append(look_at(c, np.array([gx, gy, 0]) + rng.normal(0, 0.3, 3), np.array([0, -1.0, 0])))
    for a in np.linspace(0, 2 * np.pi, spec.n_oblique, endpoint=False):
        c = np.array([spec.oblique_radius * np.cos(a), spec.oblique_radius * np.sin(a), spec.oblique_altitude])
        tgt = np.array([0.35 * c[0], 0.35 * c[1], 0.0])
        cams.append(look_at(c, tgt, np.array([0, 0, 1.0])))
    return cams


def tilt_transform(spec: DemoSpec) -> np.ndarray:
    """4x4 untilted -> world (the frame the COLMAP model is written in)."""
    rng = np.random.default_rng(spec.seed + 3)
    axis = rng.normal(size=3)
    axis[2] = 0
    axis /= np.linalg.norm(axis)
    th = np.deg2rad(spec.tilt_deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
    yaw = rng.uniform(0, 2 * np.pi)
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R @ Rz
    T[:3, 3] = rng.uniform(-20, 20, 3)
    return T


def _pixel_rays(K, R, t, w, h, ss):
    u = (np.arange(w * ss) + 0.5) / ss
    v = (np.arange(h * ss) + 0.5) / ss
    U, V = np.meshgrid(u, v)
    pix = np.stack([U, V, np.ones_like(U)], -1).reshape(-1, 3)
    d = pix @ np.linalg.inv(K).T @ R  # world direction = R^T K^-1 p
    c = -R.T @ t
    return np.concatenate([np.broadcast_to(c, d.shape), d], 1).astype(np.float32), np.linalg.norm(d, axis=1)


def write_demo_gcps(path: Path, spec: DemoSpec, X: np.ndarray, vis: np.ndarray, uvs: np.ndarray, names) -> None:
    """gcp_list.txt: `spec.n_gcps` of the surface points `X` (untilted frame) seen by the most
    photos, spread by farthest-point sampling, at their exact coordinates in `spec.gcp_crs` with
    their exact pixels in up to 5 photos each."""
    from .gcp import Gcp, write_gcps
    from .geodesy import Origin, crs_from_lla, lla_from_enu

    seen = vis.sum(0)
    cand = np.where(seen >= 3)[0]
    cand = cand[np.argsort(-seen[cand], kind="stable")][:2000]
    pick = [int(cand[0])]
    d = np.linalg.norm(X[cand, :2] - X[pick[0], :2], axis=1)
    while len(pick) < min(spec.n_gcps, len(cand)):
        j = int(np.argmax(d))
        pick.append(int(cand[j]))
        d = np.minimum(d, np.linalg.norm(X[cand, :2] - X[cand[j], :2], axis=1))
    geo = crs_from_lla(lla_from_enu(X[pick], Origin(*spec.geo_origin)), spec.gcp_crs)
    gcps = []
    for k, (j, xyz) in enumerate(zip(pick, geo)):
        cams = np.where(vis[:, j])[0][:5]
        gcps.append(Gcp(f"gcp{k + 1}", xyz, [names[c] for c in cams], [tuple(uvs[c, j]) for c in cams]))
    write_gcps(path, spec.gcp_crs, gcps)


def write_demo_scene(out: str | Path, spec: DemoSpec = DemoSpec(), progress=None) -> dict:
    """Write images/, sparse/0 (COLMAP), gt_mesh.ply, gcp_list.txt and demo.json under `out`."""
    import cv2
    import open3d as o3d
    import pycolmap

    from .atomic import atomic_dir

    out = Path(out)
    mesh, vid, nb = build_mesh(spec)
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    tri_obj = vid[F[:, 0]]
    tri_n = np.asarray(mesh.triangle_normals)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    cams = survey_cameras(spec)
    K = np.array([[spec.focal, 0, spec.width / 2], [0, spec.focal, spec.height / 2], [0, 0, 1.0]])
    T = tilt_transform(spec)
    Tinv = np.linalg.inv(T)
    rng = np.random.default_rng(spec.seed + 4)
    gains = 1.0 + rng.uniform(-spec.exposure, spec.exposure, len(cams))
    names = [f"img_{i:04d}.png" for i in range(len(cams))]
    with atomic_dir(out) as tmp:
        (tmp / "images").mkdir()
        for i, (R, t) in enumerate(cams):
            ss = spec.supersample
            rays, _ = _pixel_rays(K, R, t, spec.width, spec.height, ss)
            col = shade_rays(rs, rays, tri_n, tri_obj, spec.seed)
            img = col.reshape(spec.height, ss, spec.width, ss, 3).mean((1, 3)) * gains[i]
            cv2.imwrite(str(tmp / "images" / names[i]), (np.clip(img, 0, 1)[:, :, ::-1] * 255 + 0.5).astype(np.uint8))
            if progress:
                progress(i + 1, len(cams))
        # sparse points: area-weighted surface samples, tracks by exact visibility
        area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        ti = rng.choice(len(F), spec.n_points, p=area / area.sum())
        b = rng.dirichlet([1, 1, 1], spec.n_points)
        X = (V[F[ti]] * b[:, :, None]).sum(1)
        Xcol = texture(X, tri_n[ti], tri_obj[ti], spec.seed)
        obs = []  # per point: list of (cam, uv)
        vis = np.zeros((len(cams), len(X)), bool)
        uvs = np.zeros((len(cams), len(X), 2))
        for ci, (R, t) in enumerate(cams):
            Xc = X @ R.T + t
            uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
            inside = (
                (Xc[:, 2] > 0.1)
                & (uv[:, 0] >= 0)
                & (uv[:, 0] < spec.width)
                & (uv[:, 1] >= 0)
                & (uv[:, 1] < spec.height)
            )
            c = -R.T @ t
            d = X - c
            dist = np.linalg.norm(d, axis=1)
            rays = np.concatenate([np.broadcast_to(c, d.shape), d / dist[:, None]], 1).astype(np.float32)
            th = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            vis[ci] = inside & (np.abs(th - dist) < 1e-3 * dist + 1e-3)
            uvs[ci] = uv
        keep = vis.sum(0) >= 2
        rec = pycolmap.Reconstruction()
        cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", spec.focal, spec.width, spec.height)
        cam.params = np.array([spec.focal, spec.focal, spec.width / 2, spec.height / 2])
        rec.add_camera_with_trivial_rig(cam)
        for ci, (R, t) in enumerate(cams):
            sel = np.where(vis[ci] & keep)[0]
            pts2d = pycolmap.Point2DList([pycolmap.Point2D(uvs[ci, j]) for j in sel])
            img = pycolmap.Image(name=names[ci], points2D=pts2d, camera_id=1, image_id=ci + 1)
            # world = T * untilted: cam_from_world = [R|t] * T^-1
            Rw = R @ Tinv[:3, :3]
            tw = R @ Tinv[:3, 3] + t
            rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(Rw), tw))
            obs.append({int(j): k for k, j in enumerate(sel)})
        Xw = X @ T[:3, :3].T + T[:3, 3]
        for j in np.where(keep)[0]:
            tr = pycolmap.Track()
            for ci in np.where(vis[:, j])[0]:
                tr.add_element(int(ci) + 1, obs[ci][int(j)])
            rec.add_point3D(Xw[j], tr, (Xcol[j] * 255).astype(np.uint8))
        (tmp / "sparse" / "0").mkdir(parents=True)
        rec.write(str(tmp / "sparse" / "0"))
        gt = o3d.geometry.TriangleMesh(mesh)
        gt.transform(T)
        gt.compute_vertex_normals()
        o3d.io.write_triangle_mesh(str(tmp / "gt_mesh.ply"), gt)
        write_demo_gcps(tmp / "gcp_list.txt", spec, X, vis & keep, uvs, names)
        info = {
            "spec": asdict(spec),
            "world_from_untilted": T.tolist(),
            "n_buildings": nb,
            "n_images": len(cams),
            "n_points": int(keep.sum()),
            "gains": gains.tolist(),
            "up": T[:3, 2].tolist(),
            "geo_origin": list(spec.geo_origin),
            "gcp_crs": spec.gcp_crs,
        }
        (tmp / "demo.json").write_text(json.dumps(info, indent=2))
    return info


def _quat_z_to(n: np.ndarray) -> np.ndarray:
    """wxyz quaternions turning +z onto the unit normals `n` [N,3]."""
    z = np.array([0.0, 0, 1])
    w = 1 + n @ z
    q = np.c_[w, np.cross(np.broadcast_to(z, n.shape), n)]
    q[w < 1e-9] = [0, 1, 0, 0]  # straight down: half a turn about x
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def gt_splats(spec: DemoSpec, origin, half: float, spacing: float, seed: int = 7) -> dict:
    """The ground truth as flat splats (a perfect model, for checking what renders a model:
    the orthophoto, exports) in east-north-up metres at `origin` (a `core.geodesy.Origin`):
    surface samples every `spacing` metres within `half` of the centre, discs along the surface
    coloured by the texture. Keys as `merger.ply.write_ply` takes them."""
    from .geodesy import Origin, enu_from_lla, lla_from_enu

    mesh, vid, _ = build_mesh(spec)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    tri_n, tri_obj = np.asarray(mesh.triangle_normals), vid[F[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    area = np.where((np.abs(V[F].mean(1)[:, :2]) < half).all(1), area, 0.0)
    rng = np.random.default_rng(seed)
    n = int(area.sum() / spacing**2)
    ti = rng.choice(len(F), n, p=area / area.sum())
    P = (V[F[ti]] * rng.dirichlet([1, 1, 1], n)[:, :, None]).sum(1)
    lla = lla_from_enu(P, Origin(*spec.geo_origin))
    return {
        "means": enu_from_lla(lla[:, 0], lla[:, 1], lla[:, 2], origin),
        "quats": _quat_z_to(tri_n[ti]),
        "scales": np.c_[np.full((n, 2), 0.9 * spacing), np.full(n, 1e-3)],
        "opacities": np.full(n, 0.95),
        "colors": texture(P, tri_n[ti], tri_obj[ti], spec.seed),
    }


def gt_ortho(spec: DemoSpec, x0: float, y1: float, gsd: float, width: int, height: int, crs: str, ss: int = 3):
    """The ground truth seen straight down on a north-up grid of `crs` (pixel (c, r)'s corner at
    (x0 + c gsd, y1 - r gsd)): (mean colour of `ss` x `ss` rays per pixel [h,w,3], the surface's
    height in `crs` at each pixel centre [h,w])."""
    import open3d as o3d

    from .geodesy import Origin, crs_from_lla, enu_from_lla, lla_from_crs, lla_from_enu

    mesh, vid, _ = build_mesh(spec)
    F = np.asarray(mesh.triangles)
    tri_n, tri_obj = np.asarray(mesh.triangle_normals), vid[F[:, 0]]
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    o = Origin(*spec.geo_origin)

    def rays_at(dc: float, dr: float) -> np.ndarray:
        c, r = np.meshgrid(np.arange(width) + dc, np.arange(height) + dr)
        x, y = x0 + gsd * c.ravel(), y1 - gsd * r.ravel()
        ends = []
        for h in (o.height + 200.0, o.height - 100.0):  # the CRS's vertical through the pixel
            lla = lla_from_crs(np.c_[x, y, np.full(len(x), h)], crs)
            ends.append(enu_from_lla(lla[:, 0], lla[:, 1], lla[:, 2], o))
        d = ends[1] - ends[0]
        return np.c_[ends[0], d / np.linalg.norm(d, axis=1, keepdims=True)].astype(np.float32)

    sub = (np.arange(ss) + 0.5) / ss
    rgb = sum(shade_rays(rs, rays_at(a, b), tri_n, tri_obj, spec.seed) for a in sub for b in sub) / ss**2
    rays = rays_at(0.5, 0.5)
    t = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    P = rays[:, :3].astype(float) + rays[:, 3:] * t[:, None]
    z = crs_from_lla(lla_from_enu(P, o), crs)[:, 2]
    return rgb.reshape(height, width, 3), z.reshape(height, width)
