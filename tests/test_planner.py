"""Planner on constructed scenes with known answers, and on the demo scene."""

import numpy as np
import pytest

from planner.align import alignment, estimate_up
from planner.anchors import Levels
from planner.cells import PartitionError, cell_of, split_cells
from planner.plan import assign
from planner.visibility import CameraSet


def look_at(c, target, up=(0, 0, 1.0)):
    c, target, up = map(np.asarray, (c, target, up))
    f = target - c
    f = f / np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:
        r = np.cross(f, [0, 1.0, 0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    return R, -R @ c


def camset(poses, f=100.0, w=160, h=120):
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    return CameraSet(
        np.stack([K] * len(poses)),
        np.stack([p[0] for p in poses]),
        np.stack([p[1] for p in poses]),
        np.full(len(poses), w),
        np.full(len(poses), h),
    )


def ground(x0, x1, y0, y1, step=0.5, z=0.0):
    xs, ys = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], -1)


LV = Levels(K=1, v0=0.5, fork=2, d_min=5, d_max=50)


def run_assign(poses, xyz, cells):
    level = np.zeros(len(xyz), np.int64)
    lab = cell_of(xyz[:, :2], cells)
    return assign(camset(poses), xyz, level, LV, lab, len(cells))


CELLS = [((None, None), (0.0, None)), ((0.0, None), (None, None))]  # x < 0 | x >= 0


def test_oblique_camera_outside_cell_is_assigned():
    xyz = ground(-10, 10, -5, 5)
    poses = [look_at([-25, 0, 8], [5, 0, 0])]  # centre in cell 0, looks into cell 1
    assigned, train = run_assign(poses, xyz, CELLS)
    assert assigned[0, 1] and assigned[0, 0]
    assert train[1][xyz[:, 0] < 0].any()  # expansion pulls in cell-0 anchors for cell 1


def test_camera_looking_away_is_not_assigned():
    xyz = ground(-10, 10, -5, 5)
    poses = [look_at([-25, 0, 8], [-60, 0, 0])]
    assigned, _ = run_assign(poses, xyz, CELLS)
    assert not assigned[0].any()


def test_wall_of_nearer_anchors_blocks_the_view():
    cell1 = ground(2, 10, -5, 5)
    ys, zs = np.meshgrid(np.arange(-40, 40, 0.25), np.arange(-30, 40, 0.25))
    wall = np.stack([np.full(ys.size, -3.0), ys.ravel(), zs.ravel()], -1)  # tall wall inside cell 0
    xyz = np.concatenate([cell1, wall])
    poses = [look_at([-25, 0, 8], [5, 0, 0])]
    assigned, _ = run_assign(poses, xyz, CELLS)
    assert assigned[0, 0] and not assigned[0, 1]
    # without the wall the same camera does see cell 1
    assigned2, _ = run_assign(poses, cell1, CELLS)
    assert assigned2[0, 1]


def test_equal_camera_cells_and_unique_core_membership():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-50, 50, (103, 2)) * [2.0, 1.0]
    cells, label = split_cells(xy, 4, 2)
    counts = np.bincount(label, minlength=8)
    assert counts.max() - counts.min() <= 1 and counts.sum() == 103
    inside = np.stack([cell_of(xy[i : i + 1], cells)[0] == label[i] for i in range(len(xy))])
    assert inside.all()  # every camera centre lies in its own cell
    pts = rng.uniform(-500, 500, (5000, 2))
    lab = cell_of(pts, cells)
    assert (lab >= 0).all()  # outer cells are open: the plane is covered


def test_degenerate_layouts():
    with pytest.raises(PartitionError, match="cameras"):
        split_cells(np.zeros((3, 2)) + np.arange(3)[:, None], 2, 2)
    line = np.stack([np.linspace(0, 100, 20), np.zeros(20)], -1)
    cells, label = split_cells(line, 2, 2)
    assert len(cells) == 4 and np.bincount(label).min() == 5
    assert all(c[0][1] is None and c[1][1] is None for c in cells)  # reduced to a 4x1 row


def test_up_axis_of_tilted_scene():
    rng = np.random.default_rng(1)
    pts = ground(-30, 30, -30, 30, 1.0) + rng.normal(0, 0.05, (3600, 3))
    boxes = rng.uniform(-25, 25, (200, 2))
    roofs = np.concatenate([np.c_[b + rng.uniform(-2, 2, (20, 2)), np.full(20, rng.uniform(3, 15))] for b in boxes])
    pts = np.concatenate([pts, roofs])
    axis = np.array([0.3, 0.8, 0])
    axis /= np.linalg.norm(axis)
    th = np.radians(25)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
    cams = np.c_[rng.uniform(-30, 30, (30, 2)), np.full(30, 40.0)]
    fw = np.tile([0, 0, -1.0], (30, 1))
    up = estimate_up(pts @ R.T, cams @ R.T, fw @ R.T)
    assert np.degrees(np.arccos(np.clip(up @ (R @ [0, 0, 1.0]), -1, 1))) < 2
    T = alignment(pts @ R.T, cams @ R.T, fw @ R.T)
    assert np.degrees(np.arccos(T[2, :3] @ (R @ [0, 0, 1.0]))) < 2


def test_demo_plan(demo_scene_dir, tmp_path):
    import json

    from core.config import PartitionCfg
    from core.scene import load_scene
    from planner.plan import make_plan, write_plan

    s = load_scene(demo_scene_dir / "sparse" / "0", demo_scene_dir / "images")
    p1, a1, e1 = make_plan(s, PartitionCfg(cells=(2, 2)), "h")
    p2, a2, _ = make_plan(s, PartitionCfg(cells=(2, 2)), "h")
    d1, d2 = p1.model_dump(), p2.model_dump()
    d1.pop("timings")
    d2.pop("timings")
    assert d1 == d2 and all(np.array_equal(x["xyz"], y["xyz"]) for x, y in zip(a1, a2))
    info = json.loads((demo_scene_dir / "demo.json").read_text())
    assert np.degrees(np.arccos(p1.T[2, :3] @ np.array(info["up"]))) < 2
    names = [c.name for c in s.cameras]
    core_all = sorted(n for b in p1.blocks for n in b.core_cameras)
    assert core_all == sorted(names)
    n_grid = info["spec"]["grid"] ** 2
    obliques = set(names[n_grid:])
    for b in p1.blocks:
        assert set(b.core_cameras) <= set(b.cameras)
        assert len(obliques & set(b.cameras)) > len(obliques & set(b.core_cameras))  # obliques from outside
        assert b.train_anchors > b.core_anchors > 0
    assert sum(b.core_anchors for b in p1.blocks) == p1.n_anchors
    lv, f = p1.levels, np.median([c.K[0, 0] for c in s.cameras])
    assert lv.v0 / lv.fork ** (lv.K - 1) / (lv.d_min / f) <= 1.8 + 1e-9  # the finest anchors: 1.8 px at most
    out = write_plan(tmp_path, p1, a1, e1)
    assert (out / "plan.json").is_file() and (out / "partition.png").stat().st_size > 10000
    z = np.load(out / p1.blocks[0].anchor_file)
    assert z["core"].sum() == p1.blocks[0].core_anchors


def test_assignment_matches_brute_force_zbuffer():
    """The grid-culled assignment equals a dense projection of every anchor into every camera."""
    rng = np.random.default_rng(3)
    xyz = np.concatenate([ground(-20, 20, -20, 20, 1.0), np.c_[rng.uniform(-15, 15, (400, 2)), rng.uniform(0, 8, 400)]])
    poses = [look_at([x, y, 30], [x + 5, y, 0], (0, 1.0, 0)) for x, y in rng.uniform(-20, 20, (12, 2))]
    cells, _ = split_cells(np.array([[x, y] for x, y in rng.uniform(-20, 20, (8, 2))]), 2, 2)
    assigned, train = run_assign(poses, xyz, cells)
    from planner.visibility import AnchorGrid, buffer_scale, visible_anchors

    cs = camset(poses)
    grid = AnchorGrid(xyz, np.full(len(xyz), 0.5), G=1)  # one bucket: no culling at all
    lab = cell_of(xyz[:, :2], cells)
    for c, idx, _z in visible_anchors(cs, grid, buffer_scale(cs, xyz, 0.5)):
        want = np.zeros(len(cells), bool)
        want[np.unique(lab[idx])] = True
        assert np.array_equal(want, assigned[c])


def test_anchor_normals_of_ground_wall_and_corner():
    from planner.anchors import anchor_normals

    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(0, 10, (3000, 2)), rng.normal(0, 0.01, 3000)]
    wall = np.c_[rng.uniform(0, 10, 2000), rng.normal(5, 0.01, 2000), rng.uniform(0, 5, 2000)]
    n = anchor_normals(np.array([[5, 2, 0.0], [2, 5, 2.5], [5, 5, 0.0]]), np.r_[ground, wall])
    assert abs(n[0, 2]) > 0.99 and abs(n[1, 1]) > 0.99  # ground faces up, the wall along y
    assert np.allclose(n[2], 0)  # the corner is not one plane: no prior


def test_anchors_sit_at_their_points_centroid_on_a_level_ground():
    """Points on the plane z = 0.37 (inside voxels whose centres are 0.4 - 0.37 away): every
    anchor lies on the plane, as its Gaussians will until training moves them; one per voxel."""
    from planner.anchors import build_anchors, derive_levels

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(0, 20, (5000, 2)), np.full(5000, 0.37)]
    pts[0, 2] = 0.0  # the lattice starts at z = 0
    lv = derive_levels(pts, np.full(len(pts), 20.0), K=2, v0=0.8)
    xyz, level = build_anchors(pts[1:], lv)
    for l in range(lv.K):
        k = lv.keys(xyz[level == l], l)
        assert len(np.unique(k, axis=0)) == len(k)
        assert np.abs(lv.centres(k, l)[:, 2] - 0.37).max() > 0.02  # the centres are off the plane
    assert np.abs(xyz[:, 2] - 0.37).max() < 1e-9


def test_default_v0_follows_the_photos_resolution():
    """Without partition.v0 the finest level's voxel is anchor_px pixels at the nearest camera
    distance (d_min / focal a pixel), where that lies between the points' spacing and the
    extent's rule; a coarser photo leaves the extent's v0, a sparse point cloud stops it at the
    spacing, and the cell budget stops the refinement at the last fork step that fits, counted
    as `build_anchors` counts."""
    from dataclasses import replace

    from planner.anchors import build_anchors, cell_anchor_count, derive_levels, point_spacing, resolution_v0

    g = np.arange(0.0, 100.0, 0.1)  # 100 x 50 at a spacing of 0.1
    pts = np.stack(np.meshgrid(g, g[:500]), -1).reshape(-1, 2)
    pts = np.c_[pts, np.zeros(len(pts))]
    d = np.r_[np.full(500, 20.0), np.full(500, 80.0)]  # d_min 20, d_max 80: K = 3
    base = derive_levels(pts, d)
    assert base.K == 3 and abs(base.v0 - np.linalg.norm(np.ptp(np.quantile(pts, [0.005, 0.995], 0), 0)) / 128) < 1e-9
    assert abs(point_spacing(pts) - 0.1) < 1e-4  # float32 search
    cell = (pts[:, 0] >= 50).astype(np.int64)  # two cells of 50 x 50
    for v in (base.v0, 0.3):
        lv = replace(base, v0=v)
        most = max(len(build_anchors(pts[cell == c], lv)[0]) for c in (0, 1))
        assert cell_anchor_count(pts, lv, cell) == most
    v = lambda focal, budget=10**9: resolution_v0(pts, base, focal, 1.8, budget, cell)
    fine = replace(base, v0=v(1000.0))  # a pixel at 20: 0.02, the finest voxel 0.036
    assert abs(fine.voxel(fine.K - 1) - 1.8 * 20 / 1000) < 1e-9
    assert v(100.0) == base.v0  # 0.36 at the finest level is coarser than the extent's
    assert abs(v(1e5) - 0.1) < 1e-4  # stopped at the points' spacing
    n = [cell_anchor_count(pts, replace(base, v0=base.v0 / 2**j), cell) for j in range(3)]
    assert n[0] < n[1] < n[2] < cell_anchor_count(pts, fine, cell)
    assert v(1000.0, budget=n[2]) == base.v0 / 4 and v(1000.0, budget=n[1]) == base.v0 / 2
    assert v(1000.0, budget=n[0] - 1) == base.v0  # nothing finer fits: the extent's
