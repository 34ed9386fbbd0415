"""A survey-scale synthetic scene: N full-size distorted photos over a district of the demo's
buildings, for the scale benchmark (`giga-orchestrate demo-scene OUT --cameras N`).

What it measures is memory and I/O, so photos are ray-cast at a small size through the real lens
model (OPENCV distortion) and upsampled to full size (default 4000x3000) as JPEG. The COLMAP
model (about 1M points and 5M observations at N = 2,000) is written with `core.colmap_bin`, the
ground-truth mesh beside it. Deterministic for a seed; images are encoded in parallel."""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np


@dataclass
class SurveySpec:
    cameras: int = 250
    seed: int = 0
    width: int = 4000  # stored photo size
    height: int = 3000
    render_width: int = 320  # ray-cast size (upsampled to width x height)
    hfov_deg: float = 62.0
    dist: tuple = (-0.08, 0.03, 0.0005, -0.0003)  # OPENCV k1, k2, p1, p2
    altitude: float = 30.0
    oblique_every: int = 5  # every k-th camera looks 35 degrees off nadir
    points: int = 0  # surface samples (0: 700 per camera: about 1M points at N = 2,000)
    buildings_per_km2: float = 4500.0
    jpeg_quality: int = 88
    # EXIF GPS in every photo: the true centre plus Gaussian noise of (horizontal, vertical) sigma
    # in metres; None writes none. The world frame is east-north-up at `geo_origin` (WGS84).
    gps_sigma: Optional[tuple[float, float]] = None
    geo_origin: tuple[float, float, float] = (46.8427, -91.9935, 180.0)
    # the COLMAP model's frame: sfm = scale * R world + t, R a tilt of `sfm_tilt_deg` about a
    # random axis and a random heading (1 / 0: the world's own metres), as SfM leaves it
    sfm_scale: float = 1.0
    sfm_tilt_deg: float = 0.0


def _grid(n: int) -> tuple[int, int]:
    gx = int(np.ceil(np.sqrt(n)))
    return gx, int(np.ceil(n / gx))


def district(spec: SurveySpec, extent: tuple[float, float]):
    """Ground grid + buildings (boxes, towers, L blocks as in the demo) -> (V, F, object id per face)."""
    rng = np.random.default_rng(spec.seed)
    ex, ey = extent
    nx, ny = max(8, int(ex / 8)), max(8, int(ey / 8))
    xs = np.linspace(-ex * 0.6, ex * 0.6, nx + 1)
    ys = np.linspace(-ey * 0.6, ey * 0.6, ny + 1)
    X, Y = np.meshgrid(xs, ys)
    Z = 0.4 * np.sin(X / 6.0) * np.cos(Y / 7.0)
    V = [np.stack([X, Y, Z], -1).reshape(-1, 3)]
    a = (np.arange(ny)[:, None] * (nx + 1) + np.arange(nx)[None]).reshape(-1)
    F = [np.concatenate([np.stack([a, a + 1, a + nx + 2], 1), np.stack([a, a + nx + 2, a + nx + 1], 1)])]
    obj = [np.zeros(len(F[0]), int)]
    nv = len(V[0])
    box_f = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ]
    )

    def box(lo, hi):
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        return np.array(
            [
                [x0, y0, z0],
                [x1, y0, z0],
                [x1, y1, z0],
                [x0, y1, z0],
                [x0, y0, z1],
                [x1, y0, z1],
                [x1, y1, z1],
                [x0, y1, z1],
            ],
            float,
        ), box_f

    def tower(c, r, h, k=16):
        t = np.linspace(0, 2 * np.pi, k, endpoint=False)
        ring = np.stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)], 1)
        v = np.concatenate([np.c_[ring, np.full(k, -0.5)], np.c_[ring, np.full(k, h)], [[c[0], c[1], h]]])
        i = np.arange(k)
        j = (i + 1) % k
        f = np.concatenate(
            [np.stack([i, j, j + k], 1), np.stack([i, j + k, i + k], 1), np.stack([i + k, j + k, np.full(k, 2 * k)], 1)]
        )
        return v, f

    n_b = int(spec.buildings_per_km2 * ex * ey / 1e6)
    cell = np.sqrt(ex * ey / max(n_b, 1))
    gx, gy = max(1, int(ex / cell)), max(1, int(ey / cell))
    for k in range(gx * gy):  # one building per cell of a jittered grid: no overlaps
        i, j = k % gx, k // gx
        c = np.array([(i + 0.5) / gx - 0.5, (j + 0.5) / gy - 0.5]) * [ex, ey] + rng.uniform(-0.15, 0.15, 2) * cell
        sx, sy = rng.uniform(0.3, 0.6, 2) * cell
        h = rng.uniform(3, 12)
        shape = k % 3
        if shape == 0:
            parts = [box([c[0] - sx / 2, c[1] - sy / 2, -0.5], [c[0] + sx / 2, c[1] + sy / 2, h])]
        elif shape == 1:
            parts = [tower(c, min(sx, sy) / 2, h)]
        else:
            parts = [
                box([c[0] - sx / 2, c[1] - sy / 2, -0.5], [c[0] + sx / 2, c[1] - sy / 2 + 0.35 * sy, h]),
                box([c[0] - sx / 2, c[1] - sy / 2, -0.5], [c[0] - sx / 2 + 0.35 * sx, c[1] + sy / 2, h * 0.6]),
            ]
        for v, f in parts:
            V.append(v)
            F.append(f + nv)
            obj.append(np.full(len(f), k % 63 + 1))
            nv += len(v)
    return np.concatenate(V), np.concatenate(F), np.concatenate(obj)


def _look(c, target, up):
    f = target - c
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:
        r = np.cross(f, [1.0, 0, 0])
    r /= np.linalg.norm(r)
    return np.stack([r, np.cross(f, r), f])


def poses(spec: SurveySpec):
    """A nadir grid (spacing for about 7 views of every ground point, 5 after occlusion and edges) with every k-th camera
    oblique; returns rotations [N,3,3] (world->cam), centres [N,3] and the district extent."""
    rng = np.random.default_rng(spec.seed + 2)
    w_fp = 2 * spec.altitude * np.tan(np.deg2rad(spec.hfov_deg) / 2)
    h_fp = w_fp * spec.height / spec.width
    step = np.sqrt(w_fp * h_fp / 7.0)
    gx, gy = _grid(spec.cameras)
    Rs, Cs = [], []
    for k in range(spec.cameras):
        i, j = k % gx, k // gx
        c = np.array([(i - (gx - 1) / 2) * step, (j - (gy - 1) / 2) * step, spec.altitude]) + rng.normal(0, 0.3, 3)
        if spec.oblique_every and k % spec.oblique_every == spec.oblique_every - 1:
            a = rng.uniform(0, 2 * np.pi)
            tgt = (
                c + np.array([np.cos(a), np.sin(a), 0]) * spec.altitude * np.tan(np.deg2rad(35)) - [0, 0, spec.altitude]
            )
            R = _look(c, tgt, np.array([0, 0, 1.0]))
        else:
            R = _look(c, c - [0, 0, spec.altitude] + rng.normal(0, 0.4, 3), np.array([0, -1.0, 0]))
        Rs.append(R)
        Cs.append(c)
    extent = (gx * step + w_fp, gy * step + h_fp)
    return np.stack(Rs), np.stack(Cs), extent


def intrinsics(spec: SurveySpec) -> np.ndarray:
    f = spec.width / 2 / np.tan(np.deg2rad(spec.hfov_deg) / 2)
    return np.array([[f, 0, spec.width / 2], [0, f, spec.height / 2], [0, 0, 1.0]])


def sfm_from_world(spec: SurveySpec) -> np.ndarray:
    """4x4 similarity from the world (east-north-up metres) to the COLMAP model's frame."""
    rng = np.random.default_rng(spec.seed + 7)
    axis = np.r_[rng.normal(size=2), 0.0]
    axis /= np.linalg.norm(axis)
    th = np.deg2rad(spec.sfm_tilt_deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    yaw = rng.uniform(0, 2 * np.pi) if spec.sfm_tilt_deg else 0.0
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    M = np.eye(4)
    M[:3, :3] = spec.sfm_scale * (np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx) @ Rz
    M[:3, 3] = rng.uniform(-50, 50, 3) if spec.sfm_tilt_deg else 0.0
    return M


def gps_fixes(spec: SurveySpec, centres: np.ndarray) -> np.ndarray:
    """[N,3] latitude, longitude, height the photos record: the true centres plus noise."""
    from .geodesy import Origin, lla_from_enu

    rng = np.random.default_rng(spec.seed + 8)
    sh, sv = spec.gps_sigma
    noisy = centres + rng.normal(0, 1, centres.shape) * np.array([sh, sh, sv])
    return lla_from_enu(noisy, Origin(*spec.geo_origin))


def _encode(args):
    """(low-res BGR uint8, path, size, quality, GPS fix or None): upsample and write one JPEG
    (a pool worker), with the fix as EXIF GPS."""
    import cv2

    small, path, size, q, fix = args
    big = cv2.resize(small, size, interpolation=cv2.INTER_LINEAR)
    ok, data = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, q])
    if not ok:
        raise OSError(f"{path}: could not encode")
    data = data.tobytes()
    if fix is not None:
        from PIL import Image

        from .gps import GPS_IFD, gps_exif, insert_exif

        e = Image.Exif()
        e.get_ifd(GPS_IFD).update(gps_exif(*fix))
        data = insert_exif(data, e)
    with open(path, "wb") as f:
        f.write(data)
    return os.path.getsize(path)


def write_survey_scene(
    out: str | Path, spec: SurveySpec = SurveySpec(), progress=None, workers: int | None = None
) -> dict:
    """Write images/*.jpg, sparse/0 (COLMAP binary), gt_mesh.ply and survey.json under `out`."""
    import cv2
    import open3d as o3d

    from .atomic import atomic_dir
    from .colmap_bin import BinCamera, BinImage, BinPoints, rotmat_to_qvec, write_cameras, write_images, write_points3D
    from .demo_scene import shade_rays, texture

    out = Path(out)
    Rs, Cs, extent = poses(spec)
    V, F, obj = district(spec, extent)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    mesh.compute_triangle_normals()
    tri_n = np.asarray(mesh.triangle_normals)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    K = intrinsics(spec)
    dist = np.array(spec.dist, float)
    rw = spec.render_width
    rh = int(round(rw * spec.height / spec.width))
    # rays of the low-res render through the lens: distorted pixel -> normalised pinhole ray
    u = (np.arange(rw) + 0.5) * spec.width / rw
    v = (np.arange(rh) + 0.5) * spec.height / rh
    U, Vv = np.meshgrid(u, v)
    nrm = cv2.undistortPoints(np.stack([U, Vv], -1).reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    dirs_c = np.c_[nrm, np.ones(len(nrm))]
    rng = np.random.default_rng(spec.seed + 4)
    gains = 1.0 + rng.uniform(-0.15, 0.15, spec.cameras)
    names = [f"{k // 500:02d}/img_{k:05d}.jpg" for k in range(spec.cameras)]  # 500 photos a folder
    fixes = gps_fixes(spec, Cs) if spec.gps_sigma is not None else [None] * spec.cameras
    S = sfm_from_world(spec)
    s_sfm = float(np.cbrt(np.linalg.det(S[:3, :3])))
    Q = S[:3, :3] / s_sfm
    to_sfm = lambda X: X @ S[:3, :3].T + S[:3, 3]
    with atomic_dir(out) as tmp, ProcessPoolExecutor(workers or min(2, os.cpu_count() or 1)) as pool:
        for n in {Path(x).parent for x in names}:
            (tmp / "images" / n).mkdir(parents=True, exist_ok=True)
        futs = []
        for k in range(spec.cameras):
            R, c = Rs[k], Cs[k]
            d = dirs_c @ R  # world directions (R^T d_c)
            rays = np.concatenate([np.broadcast_to(c, d.shape), d], 1).astype(np.float32)
            col = shade_rays(rs, rays, tri_n, obj, spec.seed)
            small = (np.clip(col.reshape(rh, rw, 3) * gains[k], 0, 1)[:, :, ::-1] * 255 + 0.5).astype(np.uint8)
            futs.append(
                pool.submit(
                    _encode,
                    (
                        small,
                        str(tmp / "images" / names[k]),
                        (spec.width, spec.height),
                        spec.jpeg_quality,
                        None if fixes[k] is None else tuple(map(float, fixes[k])),
                    ),
                )
            )
            if len(futs) > 8:  # keep the queue short (memory)
                futs.pop(0).result()
            if progress:
                progress(k + 1, spec.cameras)
        for f in futs:
            f.result()
        # sparse points: area-weighted surface samples; tracks by exact visibility in each photo
        Vt = V[F]
        area = 0.5 * np.linalg.norm(np.cross(Vt[:, 1] - Vt[:, 0], Vt[:, 2] - Vt[:, 0]), axis=1)
        # sampled on the surface under the cameras (the district reaches past them, unseen)
        lo_xy, hi_xy = Cs[:, :2].min(0) - 5, Cs[:, :2].max(0) + 5
        ctr = Vt.mean(1)[:, :2]
        area = area * np.all((ctr >= lo_xy) & (ctr <= hi_xy), 1)
        n_pts = spec.points or 700 * spec.cameras
        ti = rng.choice(len(F), n_pts, p=area / area.sum())
        b = rng.dirichlet([1, 1, 1], n_pts)
        X = (Vt[ti] * b[:, :, None]).sum(1)
        Xcol = (texture(X, tri_n[ti], obj[ti], spec.seed) * 255).astype(np.uint8)
        cell = 10.0
        key = np.floor(X[:, :2] / cell).astype(np.int64)
        order = np.lexsort((key[:, 1], key[:, 0]))
        ks = key[order]
        obs_cam, obs_pt, obs_xy = [], [], []
        foot = spec.altitude * np.tan(np.deg2rad(spec.hfov_deg) / 2 + np.deg2rad(40)) + 5
        for k in range(spec.cameras):
            R, c = Rs[k], Cs[k]
            lo = np.floor((c[:2] - foot) / cell).astype(np.int64)
            hi = np.floor((c[:2] + foot) / cell).astype(np.int64)
            i0 = np.searchsorted(ks[:, 0], lo[0], "left")
            i1 = np.searchsorted(ks[:, 0], hi[0], "right")
            cand = order[i0:i1]
            cand = cand[(key[cand, 1] >= lo[1]) & (key[cand, 1] <= hi[1])]
            Xc = (X[cand] - c) @ R.T
            front = Xc[:, 2] > 0.5
            cand, Xc = cand[front], Xc[front]
            uv, _ = cv2.projectPoints(Xc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
            uv = uv.reshape(-1, 2)
            pin = Xc[:, :2] / Xc[:, 2:3]
            inside = (
                (uv[:, 0] >= 0)
                & (uv[:, 0] < spec.width)
                & (uv[:, 1] >= 0)
                & (uv[:, 1] < spec.height)
                & (np.abs(pin).max(1) < 1.5)
            )
            cand, uv = cand[inside], uv[inside]
            dvec = X[cand] - c
            dd = np.linalg.norm(dvec, axis=1)
            rays = np.concatenate([np.broadcast_to(c, dvec.shape), dvec / dd[:, None]], 1).astype(np.float32)
            th = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            vis = np.abs(th - dd) < 2e-3 * dd + 2e-3
            obs_cam.append(np.full(int(vis.sum()), k))
            obs_pt.append(cand[vis])
            obs_xy.append(uv[vis])
        oc, op, oxy = np.concatenate(obs_cam), np.concatenate(obs_pt), np.concatenate(obs_xy)
        cnt = np.bincount(op, minlength=len(X))
        keep = cnt >= 2
        m = keep[op]
        oc, op, oxy = oc[m], op[m], oxy[m]
        new_id = np.cumsum(keep) - 1  # point3D ids 1..P
        # keypoint index of each observation within its image (observations sorted by camera)
        by_cam = np.argsort(oc, kind="stable")
        oc, op, oxy = oc[by_cam], op[by_cam], oxy[by_cam]
        starts = np.searchsorted(oc, np.arange(spec.cameras))
        kp = np.arange(len(oc)) - starts[oc]
        images = []
        for k in range(spec.cameras):
            s, e = starts[k], (starts[k + 1] if k + 1 < spec.cameras else len(oc))
            images.append(
                BinImage(
                    k + 1,
                    names[k],
                    1,
                    rotmat_to_qvec(Rs[k] @ Q.T),
                    -(Rs[k] @ Q.T) @ to_sfm(Cs[k]),
                    oxy[s:e],
                    new_id[op[s:e]] + 1,
                )
            )
        by_pt = np.lexsort((oc, new_id[op]))
        P = int(keep.sum())
        offs = np.zeros(P + 1, np.int64)
        np.cumsum(np.bincount(new_id[op], minlength=P), out=offs[1:])
        pts = BinPoints(
            np.arange(1, P + 1, dtype=np.uint64),
            to_sfm(X[keep]),
            Xcol[keep],
            np.full(P, 0.5),
            offs,
            (oc[by_pt] + 1).astype(np.uint32),
            kp[by_pt].astype(np.uint32),
        )
        sp = tmp / "sparse" / "0"
        sp.mkdir(parents=True)
        write_cameras(
            sp / "cameras.bin",
            [BinCamera(1, "OPENCV", spec.width, spec.height, np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist])],
        )
        write_images(sp / "images.bin", images)
        write_points3D(sp / "points3D.bin", pts)
        gt = o3d.geometry.TriangleMesh(mesh)
        gt.transform(S)
        gt.compute_vertex_normals()
        o3d.io.write_triangle_mesh(str(tmp / "gt_mesh.ply"), gt)
        info = {
            "spec": asdict(spec),
            "n_images": spec.cameras,
            "n_points": P,
            "n_observations": int(len(oc)),
            "extent_m": list(extent),
            "triangles": int(len(F)),
            "image_bytes": int(sum(p.stat().st_size for p in (tmp / "images").rglob("*.jpg"))),
            "sfm_from_world": S.tolist(),
            "centres_world": Cs.tolist(),
        }
        (tmp / "survey.json").write_text(json.dumps(info, indent=2))
    return info
