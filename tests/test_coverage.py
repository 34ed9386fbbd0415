"""Coverage seeding: anchors where the sparse model leaves pixels unexplained."""

import numpy as np
import pytest
import torch

from planner.anchors import Levels as _Levels
from worker.coverage import fill_depth, nearest, seed_from_projection, snap_new, sweep_depth

Levels = _Levels(K=2, v0=0.5, fork=2, d_min=8.0, d_max=12.0)  # lattice origin 0


def nadir_view(width=160, height=120, f=100.0, height_m=10.0, x=0.0, index=0):
    from worker.views import View

    R = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    c = torch.tensor([x, 0.0, height_m])
    vm = torch.eye(4)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ c
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return View(index, vm, K, c, width, height)


def plane_photo(v, h: float, seed: int = 0, contrast: float = 0.06) -> torch.Tensor:
    """Grey image [H,W] of nadir view `v` looking at a horizontal plane z = h whose texture is a
    sum of sinusoids in world x, y (the same texture from every camera)."""
    H, W = v.height, v.width
    f, cx, cy = v.K[0, 0], v.K[0, 2], v.K[1, 2]
    vv, uu = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    s = v.center[2] - h
    X, Y = v.center[0] + s * (uu - cx) / f, v.center[1] - s * (vv - cy) / f
    a = torch.rand(8, 3, generator=torch.Generator().manual_seed(seed))
    img = torch.full((H, W), 0.5)
    for fr, ang, ph in a:
        k = 3 + 5 * fr
        img = img + contrast * torch.sin(k * (X * torch.cos(6.283 * ang) + Y * torch.sin(6.283 * ang)) + 6.283 * ph)
    return img


def test_sweep_depth_finds_a_canopy_above_the_filled_in_ground():
    """Filled-in depth 10 (the ground), photos of a textured plane at depth 7.75: the sweep moves
    the cells that the neighbour sees to the plane; without texture, or against a photo of
    something else, they keep the depth they had."""
    ref, nb = nadir_view(), nadir_view(x=2.0, index=1)
    gw, gh = 160 // 16, 120 // 16
    rows, cols = (t.reshape(-1) for t in torch.meshgrid(torch.arange(gh), torch.arange(gw), indexing="ij"))
    z0 = torch.full((len(rows),), 10.0)
    z, sure = sweep_depth(z0, cols, rows, 16, ref, plane_photo(ref, 2.25), [(nb, plane_photo(nb, 2.25), None)])
    # the neighbour, 2 m to the right, sees the cells whose plane point is inside its frame at every
    # depth tried: the left columns leave it (u < 0 there)
    moved = z != 10.0
    assert torch.equal(moved, sure)
    assert moved.float().mean() > 0.6, moved.reshape(gh, gw)
    assert ((z[moved] - 7.75).abs() / 7.75).max() < 0.02
    assert (moved.reshape(gh, gw)[:, :2] == False).all()  # noqa: E712  (those the neighbour cannot see)
    flat = torch.full((120, 160), 0.5)
    assert torch.equal(sweep_depth(z0, cols, rows, 16, ref, flat, [(nb, flat, None)])[0], z0)
    other, _ = sweep_depth(z0, cols, rows, 16, ref, plane_photo(ref, 2.25), [(nb, plane_photo(nb, 2.25, seed=5), None)])
    assert (other == 10.0).float().mean() > 0.9
    assert torch.equal(sweep_depth(z0, cols, rows, 16, ref, plane_photo(ref, 2.25), [])[0], z0)
    # masked pixels (the neighbour's right half) never move a depth: other content there, same result
    half = torch.ones(120, 160, 1)
    half[:, 80:] = 0
    noisy = plane_photo(nb, 2.25).clone()
    noisy[:, 80:] = torch.rand(120, 80, generator=torch.Generator().manual_seed(3))
    za, _ = sweep_depth(z0, cols, rows, 16, ref, plane_photo(ref, 2.25), [(nb, plane_photo(nb, 2.25), half)])
    zb, _ = sweep_depth(z0, cols, rows, 16, ref, plane_photo(ref, 2.25), [(nb, noisy, half)])
    assert torch.equal(za, zb) and 0 < (za != 10.0).sum() < moved.sum()
    zr, _ = sweep_depth(
        z0,
        cols,
        rows,
        16,
        ref,
        plane_photo(ref, 2.25),
        [(nb, plane_photo(nb, 2.25), None)],
        ref_mask=torch.zeros(120, 160, 1),
    )
    assert torch.equal(zr, z0)


def test_projection_seeding_with_photos_puts_the_new_anchors_on_the_canopy():
    """Anchors on the ground (z = 0) on the left; both photos show a canopy at z = 2.25 (a voxel
    centre): without the photos the new anchors sit at the ground's depth, with them on the canopy."""
    from worker.views import level_fn

    torch.manual_seed(0)
    views = [nadir_view(), nadir_view(x=2.0, index=1)]
    xy = torch.rand(3000, 2) * torch.tensor([8.0, 12.0]) - torch.tensor([8.0, 6.0])
    xyz, lev = snap_new(
        torch.cat([xy, torch.zeros(3000, 1)], 1),
        torch.zeros(3000, dtype=torch.long),
        torch.zeros(0, 3),
        torch.zeros(0, dtype=torch.long),
        Levels,
    )
    photos = [plane_photo(v, 2.25) for v in views]
    plain, _ = seed_from_projection(xyz, lev, views, Levels, level_fn(Levels), cell=16)
    swept, _ = seed_from_projection(
        xyz, lev, views, Levels, level_fn(Levels), cell=16, photo=lambda k: photos[k], nbrs=[[1], [0]]
    )
    assert plain[:, 2].abs().max() < 0.5 + 1e-6
    on_canopy = (swept[:, 2] - 2.25).abs() < 0.25 + 1e-6
    assert len(swept) > 0.8 * len(plain) and on_canopy.float().mean() > 0.6, swept[:, 2]


def test_fill_depth_keeps_values_and_fills_holes_from_neighbours():
    yy, xx = torch.meshgrid(torch.arange(20.0), torch.arange(30.0), indexing="ij")
    depth = 5 + 0.1 * xx + 0.05 * yy  # a tilted plane seen in depth
    w = (torch.rand(20, 30, generator=torch.Generator().manual_seed(0)) > 0.7).float()
    w[:, 20:] = 0  # a wide hole: needs several widenings
    f = fill_depth(depth * w, w)
    assert torch.equal(f[w > 0], depth[w > 0])
    assert (f > 0).all()
    assert f.min() >= depth[w > 0].min() - 1e-5 and f.max() <= depth[w > 0].max() + 1e-5  # no extrapolation
    near = (w == 0) & (xx < 20)  # holes among known cells: close to the plane
    assert (f[near] - depth[near]).abs().max() < 0.5
    assert torch.equal(fill_depth(torch.zeros(4, 4), torch.zeros(4, 4)), torch.zeros(4, 4))


def test_projection_seeding_fills_an_empty_half_on_the_surface():
    torch.manual_seed(0)
    v = nadir_view()
    # ground z = 0 seen from 10 m: the camera sees x in [-8, 8], y in [-6, 6]; anchors on the left half only
    xy = torch.rand(3000, 2) * torch.tensor([8.0, 12.0]) - torch.tensor([8.0, 6.0])
    xyz = torch.cat([xy, torch.zeros(3000, 1)], 1)
    lev = torch.zeros(3000, dtype=torch.long)
    xyz, lev = snap_new(xyz, lev, xyz[:0], lev[:0], Levels)
    from worker.views import level_fn

    new, new_lev = seed_from_projection(xyz, lev, [v], Levels, level_fn(Levels), cell=16)
    assert len(new) >= 0.9 * 5 * 8  # the right half: 5 x 8 cells of 16 px
    assert (new[:, 0] > -0.5).float().mean() > 0.95  # where nothing was
    assert new[:, 2].abs().max() < 0.5 + 1e-6  # on the ground, within a voxel
    for l in new_lev.unique().tolist():  # on the level's grid, never on an anchor
        vs = Levels.v0 / Levels.fork**l
        k_new = torch.floor(new[new_lev == l] / vs).long()
        k_old = torch.floor(xyz[lev == l] / vs).long()
        assert torch.allclose(new[new_lev == l], (k_new + 0.5) * vs)
        assert not (k_new[:, None] == k_old[None]).all(-1).any()
    # the cell footprint at 10 m (16 px / 100 px * 10 m = 1.6 m) is coarser than v0: level 0
    assert (new_lev == 0).all()
    again, _ = seed_from_projection(
        torch.cat([xyz, new]), torch.cat([lev, new_lev]), [v], Levels, level_fn(Levels), cell=16
    )
    assert len(again) < 0.1 * len(new)  # covered now


def test_nearest_matches_brute_force():
    g = torch.Generator().manual_seed(1)
    q, r = torch.rand(50, 3, generator=g), torch.rand(70, 3, generator=g)
    assert torch.equal(nearest(q, r, chunk=7), torch.cdist(q, r).argmin(1))


@pytest.mark.slow
def test_a_region_without_sfm_points_is_not_black_in_a_held_out_view(tmp_path):
    """The real flight with every SfM point seen in the left half of a held-out photo removed:
    trained with coverage seeding, that half of the held-out view renders (opaque, close to the
    photo); without it, it stays mostly empty."""
    import shutil

    from conftest import BRIGHTON, write_config

    from core.colmap_bin import BinPoints, read_points3D, write_points3D
    from core.config import load_config
    from core.scene import load_scene, scene_from_config
    from orchestrator.stages import stage_plan
    from worker.losses import psnr
    from worker.train import train_block
    from worker.views import level_fn, load_block_model, plan_views, render_view

    d = tmp_path / "s"
    shutil.copytree(BRIGHTON, d)
    full = load_scene(d / "sparse" / "0", d / "images", downscale=8)
    held = 12  # test_every 6 holds out 0, 6, 12
    cam = full.cameras[held]
    uv, z = cam.project(full.points)
    hole = (z > 0) & (uv[:, 0] >= -5) & (uv[:, 0] < cam.width / 2) & (uv[:, 1] >= -5) & (uv[:, 1] < cam.height + 5)
    pts = read_points3D(d / "sparse" / "0" / "points3D.bin")
    # drop the points (matched by position) and their tracks
    drop = set(map(tuple, np.round(full.points[hole], 6)))
    keep = np.array([tuple(np.round(p, 6)) not in drop for p in pts.xyz])
    n_el = np.diff(pts.track_offsets)
    el_keep = np.repeat(keep, n_el)
    offs = np.concatenate([[0], np.cumsum(n_el[keep])])
    write_points3D(
        d / "sparse" / "0" / "points3D.bin",
        BinPoints(
            pts.ids[keep],
            pts.xyz[keep],
            pts.rgb[keep],
            pts.error[keep],
            offs,
            pts.track_image[el_keep],
            pts.track_point2D[el_keep],
        ),
    )
    assert 0.15 < hole.mean() < 0.6
    res = {}
    for coverage in (True, False):
        run = tmp_path / f"run_{coverage}"
        cfg = load_config(
            write_config(
                tmp_path / f"c{coverage}.yaml",
                d,
                run,
                scene={"downscale": 8, "test_every": 6, "gt_mesh": None},
                partition={"cells": [1, 1]},
                train={
                    "iterations": 300,
                    "checkpoint_every": 300,
                    "log_every": 50,
                    "threads": 2,
                    "coverage": coverage,
                    "coverage_cell": 4,
                    "random_background": True,
                },
            )
        )
        scene = scene_from_config(cfg)
        plan = stage_plan(cfg, scene, run, quiet=True)
        train_block(run / "plan", 0, scene, cfg, run / "blocks" / "0")
        model, _ = load_block_model(run / "blocks" / "0", cfg)
        v = plan_views(scene, plan, [held])[0]
        with torch.no_grad():
            _, out = render_view(model, v, level_fn(plan.lv()))
        half = slice(0, v.width // 2 - 2)
        gt = torch.from_numpy(scene.image(held))
        res[coverage] = (float(out.alpha[:, half].mean()), psnr(out.image[:, half], gt[:, half]))
    assert res[True][0] > 0.9, res  # the hole renders
    assert res[False][0] < res[True][0] - 0.15, res  # it did not before
    assert res[True][1] > res[False][1] + 1.0, res
