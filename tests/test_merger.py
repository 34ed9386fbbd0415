"""Merger: exact union of core anchors, PLY export that renders like the model, tiled TSDF equal
to the single-grid result, and bad inputs that leave the old merge intact."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from conftest import write_config


@pytest.fixture(scope="module")
def trained(tiny_scene, tmp_path_factory):
    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan
    from worker.train import train_block

    tmp = tmp_path_factory.mktemp("merge")
    cfgp = write_config(
        tmp / "s.yaml",
        tiny_scene,
        tmp / "run",
        train={"iterations": 120, "densify_every": 20, "densify_from": 0.2, "multiview_from": 0.9},
    )
    cfg = load_config(cfgp)
    scene = scene_from_config(cfg)
    plan = stage_plan(cfg, scene, cfg.output, quiet=True)
    for b in plan.blocks:
        train_block(cfg.output / "plan", b.id, scene, cfg, cfg.output / "blocks" / str(b.id))
    return cfg, scene, plan


def test_merge_is_exact_union_of_core_anchors(trained):
    from merger.merge import merge_blocks
    from planner.cells import in_cell
    from worker.checkpoint import load

    cfg, scene, plan = trained
    run = cfg.output
    expanded = []
    for b in plan.blocks:
        z = np.load(run / "plan" / b.anchor_file)
        expanded.append({tuple(np.round(x, 4)) for x in z["xyz"]})
    assert expanded[0] & expanded[1], "blocks must share expanded anchors for this test to mean anything"
    # an anchor is its level and position (a voxel and its child holding the same points share
    # their centroid)
    key = lambda x, l: (int(l), *np.round(x, 4))
    want = set()
    for b in plan.blocks:  # every trained anchor (grown ones too) that lies in its own cell
        st = load(run / "blocks" / str(b.id) / "ckpt.pt")["model"]
        xyz, lev = st["xyz"].numpy(), st["level"].numpy()
        keep = in_cell(xyz[:, :2].astype(np.float64), (tuple(b.bounds.min), tuple(b.bounds.max)))
        want |= {(b.id, key(x, l)) for x, l in zip(xyz[keep], lev[keep])}
    merged = merge_blocks(run, cfg, plan)
    got = [(i, key(x, l)) for i, m in merged.blocks for x, l in zip(m.xyz.numpy(), m.level.numpy())]
    assert len(got) == len(set(got)) == len(want) and set(got) == want
    allxyz = [x for _, x in got]
    assert len(allxyz) == len(set(allxyz))  # no anchor kept by two blocks


def test_exported_ply_in_a_plain_3dgs_render_scores_like_the_model(trained, tmp_path):
    """The PLY as a splat viewer reads it (header names, logit opacity, log scales, SH on world
    directions from the camera centre), rendered with no decoder from the held-out views: as
    good as the model's own renders (issue 16: within 0.3 dB). `make demo` measures the same at
    a size where the levels of detail matter (README)."""
    from merger.export import render_splats, write_splats
    from merger.merge import merge_blocks
    from merger.ply import read_ply
    from worker.losses import psnr
    from worker.views import plan_views

    cfg, scene, plan = trained
    merged = merge_blocks(cfg.output, cfg, plan)
    test = scene.held_out(cfg.scene)
    assert test
    gt = {i: torch.from_numpy(scene.image(i)) for i in test}
    model = np.mean([psnr(merged.render(v).image, gt[v.index]) for v in plan_views(scene, plan, test)])
    res = {}
    for deg, lod in ((3, "auto"), (0, "auto"), (3, "finest")):
        path = tmp_path / f"{deg}{lod}.ply"
        n = write_splats(path, merged, scene, cfg, plan, deg, lod)
        head = path.read_bytes()[:3000].decode(errors="ignore")
        n_rest = 3 * ((deg + 1) ** 2 - 1)
        assert f"element vertex {n}" in head and ("property float f_rest_%d" % (n_rest - 1) in head) == (deg > 0)
        assert "property float f_rest_%d" % n_rest not in head
        g = read_ply(path)
        ps = [
            psnr(
                render_splats(
                    g, scene.cameras[i].viewmat, scene.cameras[i].K, scene.cameras[i].width, scene.cameras[i].height
                ).image,
                gt[i],
            )
            for i in test
        ]
        res[(deg, lod)] = (n, float(np.mean(ps)))
    assert res[(3, "auto")][1] > model - 0.3, (model, res)
    assert res[(0, "auto")][1] > model - 0.3, (model, res)
    if plan.levels.K > 1:
        assert res[(3, "finest")][0] > res[(3, "auto")][0], res


def gt_frames(scene_dir):
    import open3d as o3d

    from core.scene import load_scene
    from merger.tsdf import frames_from_mesh

    s = load_scene(scene_dir / "sparse" / "0", scene_dir / "images")
    mesh = o3d.io.read_triangle_mesh(str(scene_dir / "gt_mesh.ply"))
    return frames_from_mesh(mesh, s.cameras, [s.image(i) for i in range(len(s.cameras))]), mesh


def test_tiled_tsdf_equals_single_grid(tiny_scene):
    from merger.evaluate import _dist_to_mesh, sample_mesh
    from merger.tsdf import fuse

    frames, gt = gt_frames(tiny_scene)
    voxel, trunc = 0.25, 1.0
    one, s1 = fuse(frames, voxel, trunc, budget_mb=4000, depth_max=80)
    tiled, s2 = fuse(frames, voxel, trunc, budget_mb=40, depth_max=80)
    assert s1["tiles"] == 1 and s2["tiles"] >= 4
    F = np.sort(np.asarray(tiled.triangles), axis=1)
    assert len(np.unique(F, axis=0)) == len(F)  # no duplicated faces
    a, b = sample_mesh(one, 50000), sample_mesh(tiled, 50000)
    tau = 0.05 * voxel
    p = (_dist_to_mesh(one, b) < tau).mean()
    r = (_dist_to_mesh(tiled, a) < tau).mean()
    assert 2 * p * r / (p + r) > 0.99
    # and the fused surface is the true one
    assert np.median(_dist_to_mesh(gt, b)) < 0.5 * voxel
    # welded: tile borders leave no open seam beyond what the single grid has
    e1 = len(one.get_non_manifold_edges(allow_boundary_edges=False))
    e2 = len(tiled.get_non_manifold_edges(allow_boundary_edges=False))
    assert abs(e1 - e2) <= 0.01 * max(1, len(np.asarray(one.triangles)))


def test_exact_depth_fuses_onto_the_surface_without_an_offset(tiny_scene):
    """The ground truth's exact depth frames fused: the mesh lies on the roofs and the ground, not
    a fraction of a voxel below them (a half-pixel shift of the frames against Open3D's lookup put
    it a third of a voxel low), and on the walls within a third of a voxel."""
    import json

    import open3d as o3d

    from merger.tsdf import fuse

    frames, gt = gt_frames(tiny_scene)
    voxel = 0.25
    mesh, _ = fuse(frames, voxel, 4 * voxel, budget_mb=4000, depth_max=80)
    gt.compute_triangle_normals()
    V = np.asarray(mesh.vertices)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt))
    q = rs.compute_closest_points(o3d.core.Tensor(V.astype(np.float32)))
    N = np.asarray(gt.triangle_normals)[q["primitive_ids"].numpy()]
    signed = ((V - q["points"].numpy()) * N).sum(1)  # + outside (the normals point out)
    up = np.array(json.loads((tiny_scene / "demo.json").read_text())["up"])
    flat, wall = np.abs(N @ up) > 0.9, np.abs(N @ up) < 0.1
    assert flat.sum() > 1000 and wall.sum() > 100
    assert abs(np.median(signed[flat])) < 0.05 * voxel and np.median(np.abs(signed[flat])) < 0.15 * voxel
    assert np.median(np.abs(signed[wall])) < 0.35 * voxel


def test_pixel_footprint_of_a_nadir_camera():
    from merger.tsdf import frame_scale, pixel_footprint

    h, f = 40.0, 200.0
    vm = np.diag([1.0, -1.0, -1.0, 1.0])
    vm[2, 3] = h  # at (0, 0, h) looking down -z
    K = np.array([[f, 0, 32], [0, f, 24], [0, 0, 1.0]])
    pts = np.random.default_rng(0).uniform(-10, 10, (5000, 3)) * [1, 1, 0]
    assert abs(pixel_footprint(pts, [(K, vm, 64, 48)]) - h / f) < 1e-9
    assert abs(frame_scale(h / f, voxel=0.1) - 2.0) < 1e-9


def test_depth_pixels_coarser_than_voxels_fragment_the_fusion(tiny_scene):
    """Exact depth of the ground-truth mesh, fused at a voxel half a pixel's footprint: at the
    photos' resolution the surface comes out full of holes; frames resized by `frame_scale` (one
    pixel a voxel) recover it. Why `stage_merge` resizes its depth frames."""
    from types import SimpleNamespace

    import open3d as o3d

    from core.scene import load_scene
    from merger.evaluate import _dist_to_mesh, sample_mesh, visible_from
    from merger.tsdf import clean, frame_scale, frames_from_mesh, fuse, pixel_footprint

    s = load_scene(tiny_scene / "sparse" / "0", tiny_scene / "images")
    gt = o3d.io.read_triangle_mesh(str(tiny_scene / "gt_mesh.ply"))
    cams = [(c.K, c.viewmat, c.width, c.height) for c in s.cameras]
    fp = pixel_footprint(s.points, cams)
    voxel = fp / 2
    lo, hi = np.quantile(s.points, 0.05, 0), np.quantile(s.points, 0.95, 0)
    g = sample_mesh(gt, 40000)
    g = g[np.all((g[:, :2] >= lo[:2]) & (g[:, :2] <= hi[:2]), 1)]
    g = g[visible_from(gt, g, cams)]

    def recall(scale, min_weight=1.0):
        cs = []
        for c in s.cameras:
            w, h = round(c.width * scale), round(c.height * scale)
            K = c.K.copy()
            K[0] *= w / c.width
            K[1] *= h / c.height
            cs.append(SimpleNamespace(K=K, viewmat=c.viewmat, width=w, height=h))
        mesh, _ = fuse(
            frames_from_mesh(gt, cs), voxel, 10 * voxel, budget_mb=2000, depth_max=200, min_weight=min_weight
        )
        return float((_dist_to_mesh(clean(mesh, 0.01), g) < 0.75 * voxel).mean())

    assert frame_scale(fp, voxel) == pytest.approx(2.0)
    native, resized = recall(1.0), recall(frame_scale(fp, voxel))
    assert resized > 0.8 and resized > native + 0.08, (native, resized)
    # and surface fewer frames saw than `min_weight` is left out (13 photos: much is seen by < 3)
    assert recall(frame_scale(fp, voxel), min_weight=3.0) < resized - 0.1


@pytest.mark.slow
def test_bad_block_inputs_keep_the_old_merge(trained, tmp_path):
    from merger.merge import MergeError, merge_blocks
    from orchestrator.stages import stage_merge

    cfg, scene, plan = trained
    run = tmp_path / "run"
    shutil.copytree(cfg.output, run)
    c = cfg.model_copy(deep=True)
    c.output = run
    stage_merge(c, scene, plan, run, quiet=True)
    before = (run / "merged" / "model.pt").read_bytes()
    shutil.move(run / "blocks" / "1", tmp_path / "b1")
    with pytest.raises(MergeError, match="blocks/1"):
        stage_merge(c, scene, plan, run, force=True, quiet=True)
    assert (run / "merged" / "model.pt").read_bytes() == before
    shutil.move(tmp_path / "b1", run / "blocks" / "1")
    (run / "blocks" / "0" / "ckpt.pt").write_bytes(b"\0" * 100)
    with pytest.raises(MergeError, match="blocks/0"):
        merge_blocks(run, c, plan)
    with pytest.raises(MergeError):
        stage_merge(c, scene, plan, run, force=True, quiet=True)
    assert (run / "merged" / "model.pt").read_bytes() == before
    assert not list(run.glob(".merged*"))  # no temp folders left behind


class _Photos:
    """The calls `background_colour` makes of a scene, recording which photos it read."""

    def __init__(self, images, masks):
        self.images, self.masks, self.read = images, masks, []

    def image_u8(self, i):
        self.read.append(i)
        return self.images[i]

    def mask_u8(self, i):
        return self.masks[i]

    def gain(self, i):
        return 1.0


def test_background_is_the_photos_mean_colour_without_masked_pixels():
    from core.scene import background_colour

    red = np.zeros((4, 6, 3), np.uint8)
    red[..., 0] = 255
    half = np.zeros((4, 6, 3), np.uint8)
    half[:, :3, 1] = 255
    half[:, 3:, 2] = 255  # green | blue
    keep_left = np.zeros((4, 6), np.uint8)
    keep_left[:, :3] = 1  # blue is masked out
    s = _Photos([red, half], [None, keep_left])
    got = background_colour("photos", s, [0, 1])
    np.testing.assert_allclose(got, [24 / 36, 12 / 36, 0.0], atol=1e-6)  # 24 red pixels, 12 green
    assert background_colour("black", s, [0, 1]) is None
    np.testing.assert_allclose(background_colour((0.2, 0.4, 0.6), s, [0, 1]), [0.2, 0.4, 0.6])
    # a large survey reads at most max_photos photos, spread over all of them
    many = _Photos([red] * 100, [None] * 100)
    background_colour("photos", many, list(range(100)), max_photos=4)
    assert many.read == [0, 33, 66, 99]


def test_merged_renders_over_the_background_and_keeps_it_on_disk(trained, tmp_path):
    """Where nothing covers a pixel the merged model shows the training photos' mean colour,
    composited exactly (colour + background x (1 - alpha)); merged/model.pt keeps it, and a file
    from before backgrounds loads as black."""
    from core.scene import background_colour
    from merger.merge import load_merged, merge_blocks, save_merged
    from worker.views import plan_views

    cfg, scene, plan = trained
    train = scene.training_indices(cfg.scene)
    bg = background_colour("photos", scene, train)
    want = np.mean([scene.image(i).reshape(-1, 3).mean(0) for i in train], 0)  # same size photos
    np.testing.assert_allclose(bg, want, atol=1e-4)
    merged = merge_blocks(cfg.output, cfg, plan)
    merged.background = bg
    v = plan_views(scene, plan, scene.held_out(cfg.scene))[0]
    over, black = merged.render(v), merged.render(v, background=None)
    a = over.alpha.numpy()
    np.testing.assert_allclose(over.image.numpy(), black.image.numpy() + (1 - a) * bg, atol=1e-5)
    away = dataclasses.replace(v, viewmat=torch.diag(torch.tensor([-1.0, 1.0, -1.0, 1.0])) @ v.viewmat)
    sky = merged.render(away)  # looking away from the scene: nothing there
    assert float(sky.alpha.max()) < 1e-3
    np.testing.assert_allclose(sky.image.numpy().reshape(-1, 3).mean(0), bg, atol=1e-3)
    save_merged(tmp_path / "m.pt", merged, plan)
    np.testing.assert_allclose(load_merged(tmp_path / "m.pt", cfg).background, bg)
    old = torch.load(tmp_path / "m.pt", weights_only=True)
    del old["background"]
    torch.save(old, tmp_path / "old.pt")
    assert load_merged(tmp_path / "old.pt", cfg).background is None
    assert float(load_merged(tmp_path / "old.pt", cfg).render(away).image.abs().max()) < 1e-3


def test_background_setting_re_merges_only(trained, tmp_path):
    from core.config import ConfigError, load_config, merge_hash, plan_hash, train_hash

    cfg, _, _ = trained
    other = cfg.model_copy(deep=True)
    other.scene.background = "black"
    assert merge_hash(other) != merge_hash(cfg)
    assert train_hash(other) == train_hash(cfg) and plan_hash(other, "x") == plan_hash(cfg, "x")
    p = tmp_path / "bad.yaml"
    p.write_text("scene: {colmap: a, images: b, background: [1.5, 0, 0]}\n")
    with pytest.raises(ConfigError, match="scene.background"):
        load_config(p)


def test_a_killed_fusion_keeps_its_tiles_and_the_rerun_fuses_only_the_rest(tiny_scene, tmp_path, monkeypatch):
    import hashlib

    import merger.tsdf as tsdf

    frames, _ = gt_frames(tiny_scene)
    voxel, trunc = 0.25, 1.0
    one, s1 = tsdf.fuse(frames, voxel, trunc, budget_mb=40, depth_max=80)
    assert s1["tiles"] >= 4  # the test means something: several tiles
    calls = []
    real = tsdf.fuse_tile

    def dies_at_the_third(*a, **kw):
        calls.append(a[1])
        if len(calls) == 3:
            raise KeyboardInterrupt  # as a kill between two tiles
        return real(*a, **kw)

    monkeypatch.setattr(tsdf, "fuse_tile", dies_at_the_third)
    store = tsdf.TileStore(tmp_path / "tiles", "merge-1")
    with pytest.raises(KeyboardInterrupt):
        tsdf.fuse_stream(lambda i: frames[i], len(frames), voxel, trunc, 40, 80, store=store)
    done = sorted((tmp_path / "tiles").glob("tile_*.npz"))
    assert len(done) == 2
    digest = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in done}
    calls.clear()
    monkeypatch.setattr(tsdf, "fuse_tile", lambda *a, **kw: (calls.append(a[1]), real(*a, **kw))[1])
    store = tsdf.TileStore(tmp_path / "tiles", "merge-1")
    parts, s2 = tsdf.fuse_stream(lambda i: frames[i], len(frames), voxel, trunc, 40, 80, store=store)
    again = parts.weld()
    assert s2["tiles_kept"] == 2 and len(calls) == s1["tiles"] - 2  # only the rest was fused
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in done} == digest  # kept as they were
    assert s2["frame_renders"] <= s1["frame_renders"]  # the surface pass is not redone
    assert len(again.vertices) == len(one.vertices) and len(again.triangles) == len(one.triangles)
    assert np.allclose(again.get_min_bound(), one.get_min_bound(), atol=voxel)
    assert np.allclose(again.get_max_bound(), one.get_max_bound(), atol=voxel)
    # another merge's store is emptied, not reused
    other = tsdf.TileStore(tmp_path / "tiles", "merge-2")
    assert other.layout() is None and not list((tmp_path / "tiles").glob("tile_*.npz"))


def test_a_killed_merge_stage_resumes_its_tsdf_tiles(trained, monkeypatch, caplog):
    import logging

    import merger.tsdf as tsdf
    from merger.tsdf import _rss_mb
    from orchestrator.stages import stage_merge

    cfg, scene, plan = trained
    c = cfg.model_copy(deep=True)
    c.merge.memory_budget_mb = int(_rss_mb() + 1000)  # several tiles (about 8 here), not hundreds
    c.merge.voxel = 0.09  # (a sixth of the tiny scene's GSD: at the default half GSD one tile holds it)
    c.merge.ray_tasks = False  # the driver's own loop (a Ray session of other tests may be up)
    run = cfg.output
    real = tsdf.fuse_tile
    n = [0]

    def dies_at_the_second(*a, **kw):
        n[0] += 1
        if n[0] == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(tsdf, "fuse_tile", dies_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        stage_merge(c, scene, plan, run, force=True, quiet=True)
    assert len(list((run / "merged.tiles").glob("tile_*.npz"))) == 1
    monkeypatch.setattr(tsdf, "fuse_tile", real)
    with caplog.at_level(logging.INFO, logger="orchestrator.stages"):
        stage_merge(c, scene, plan, run, force=True, quiet=True)
    info = json.loads((run / "merged" / "merge.json").read_text())
    assert info["tsdf"]["tiles_kept"] == 1 and info["tsdf"]["tiles"] >= 3
    assert "kept 1 of" in caplog.text
    assert not (run / "merged.tiles").exists()  # done: the kept tiles are gone with the merge


TWO_NODE_MERGE = r"""
import json, sys
import ray
from ray.cluster_utils import Cluster
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]
cluster.wait_for_nodes()
ray.init(address=cluster.address, log_to_driver=False)
from core.config import load_config
from core.scene import scene_from_config
from merger.tsdf import _rss_mb
from orchestrator.stages import stage_eval, stage_merge
from planner.plan import load_plan
cfg = load_config(sys.argv[1])
cfg.merge.memory_budget_mb = int(_rss_mb() + 1000)
cfg.merge.voxel = 0.09  # several tiles on the tiny scene
scene, plan = scene_from_config(cfg), load_plan(cfg.output)
stage_merge(cfg, scene, plan, cfg.output, force=True, quiet=True)
m = stage_eval(cfg, scene, plan, cfg.output, quiet=True)
info = json.load(open(cfg.output / "merged" / "merge.json"))
print(json.dumps({"tsdf": info["tsdf"], "triangles": info["mesh_triangles"], "nodes": [n.node_id for n in nodes],
                  "ply_nodes": info["ply_nodes"], "mesh_nodes": info["mesh_nodes"],
                  "eval_nodes": m["eval_nodes"], "views": m["views"], "ply_psnr": m["ply_psnr"],
                  "mesh": m.get("mesh"), "own": m.get("block_own_psnr")}))
ray.shutdown()
cluster.shutdown()
"""


@pytest.mark.slow
def test_tsdf_tiles_and_eval_run_as_ray_tasks_on_both_nodes_of_a_two_node_cluster(trained, tmp_path):
    import os
    import subprocess
    import sys

    import yaml
    from conftest import ROOT

    from merger.tsdf import _rss_mb
    from orchestrator.stages import stage_eval, stage_merge

    cfg, scene, plan = trained
    run = tmp_path / "run"
    for d in ("plan", "blocks"):
        shutil.copytree(cfg.output / d, run / d)
    c = yaml.safe_load((cfg.output.parent / "s.yaml").read_text())
    c["output"] = str(run)
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(c))
    script = tmp_path / "merge2.py"
    script.write_text(TWO_NODE_MERGE)
    r = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "s.yaml")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "RAY_AUTH_MODE": "token"},
    )
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    per_node = out["tsdf"]["tile_nodes"]
    assert set(per_node) == set(out["nodes"]) and min(per_node.values()) >= 1  # both nodes fused tiles
    assert sum(per_node.values()) == out["tsdf"]["tiles"] >= 4
    # the first pass is spread over the nodes and each keeps its frames for the tiles it fuses:
    # a frame is rendered at most once more, by the other node (one go in tasks rendered every
    # frame again for every tile it reaches)
    assert out["tsdf"]["frame_renders"] <= 2 * out["tsdf"]["frames"], out["tsdf"]
    # the same mesh as the driver fuses alone
    local = cfg.model_copy(deep=True)
    local.merge.memory_budget_mb = int(_rss_mb() + 1000)
    local.merge.voxel = 0.09
    one = tmp_path / "local"
    for d in ("plan", "blocks"):
        shutil.copytree(cfg.output / d, one / d)
    stage_merge(local, scene, plan, one, force=True, quiet=True)
    assert json.loads((one / "merged" / "merge.json").read_text())["mesh_triangles"] == out["triangles"]
    # the mesh writer's tile shares were tasks on both nodes too
    assert set(out["mesh_nodes"]) == set(out["nodes"]) and sum(out["mesh_nodes"].values()) == out["tsdf"]["tiles"]
    # the PLY's blocks fitted on both nodes: the same Gaussians as the driver's (in block order there)
    assert set(out["ply_nodes"]) == set(out["nodes"]) and sum(out["ply_nodes"].values()) == len(plan.blocks)
    from merger.ply import read_ply

    a, b = read_ply(run / "merged" / "gaussians.ply"), read_ply(one / "merged" / "gaussians.ply")
    oa, ob = np.lexsort(a["means"].T), np.lexsort(b["means"].T)
    for k in ("means", "sh", "opacities", "scales", "quats"):
        np.testing.assert_allclose(a[k][oa], b[k][ob], atol=1e-5, err_msg=k)
    # the evaluation's tasks too: on both nodes, the same numbers as the driver's, every render
    # written (each task goes to a free node: one view chunk, one PLY chunk, one block's own views
    # or the mesh metrics)
    assert set(out["eval_nodes"]) == set(out["nodes"]), (out["eval_nodes"], out["nodes"], len(out["views"]))
    assert sum(out["eval_nodes"].values()) >= 2 * min(len(out["views"]), 4) + 1 and len(out["views"]) > 1
    m = stage_eval(local, scene, plan, one, quiet=True)
    assert list(m["views"]) == list(out["views"])
    for k, v in m["views"].items():
        assert abs(v["psnr"] - out["views"][k]["psnr"]) < 1e-3, k
    assert abs(m["ply_psnr"] - out["ply_psnr"]) < 1e-3
    # each block's own test views and the mesh metrics, done by tasks: the driver's numbers
    assert m.get("block_own_psnr") is not None and abs(m["block_own_psnr"] - out["own"]) < 1e-3
    from merger.evaluate import gt_mesh_metrics

    here = gt_mesh_metrics(cfg.scene.gt_mesh, run / "merged" / "mesh_clean.ply", plan, scene)
    assert out["mesh"]["fscore@tau"] == pytest.approx(here["fscore@tau"], abs=1e-9) and here["n_pred"] > 0
    assert sorted(p.name for p in (run / "eval" / "renders").rglob("*.png")) == sorted(
        p.name for p in (one / "eval" / "renders").rglob("*.png")
    )


def test_the_mesh_written_tile_by_tile_is_the_welded_cleaned_mesh(tiny_scene, tmp_path):
    """`write_tile_mesh` (the merge's: one tile in memory at a time) against the whole mesh welded,
    moved, given Open3D's vertex normals and cleaned in memory: the same vertices (within the weld
    tolerance), triangles, normals and, with a component threshold above one tile's share of the
    surface, the same clean mesh (components joined across tiles)."""
    import open3d as o3d

    from merger.meshfile import write_tile_mesh
    from merger.tsdf import clean, fuse_stream

    frames, _ = gt_frames(tiny_scene)
    voxel = 0.25
    parts, st = fuse_stream(lambda i: frames[i], len(frames), voxel, 1.0, 40, 80)
    assert st["tiles"] >= 4
    T = np.eye(4)
    T[:3, :3] = 1.7 * np.array([[np.cos(0.3), -np.sin(0.3), 0], [np.sin(0.3), np.cos(0.3), 0], [0, 0, 1]])
    T[:3, 3] = [5, -3, 2]
    whole = parts.weld()
    whole.transform(T)
    whole.compute_vertex_normals()
    for frac in (0.01, 0.3):
        counts = write_tile_mesh(parts, T, tmp_path / "m.ply", tmp_path / "c.ply", frac)
        for ref, name in ((whole, "m.ply"), (clean(whole, frac), "c.ply")):
            got = o3d.io.read_triangle_mesh(str(tmp_path / name))
            assert len(got.vertices) == len(ref.vertices) and len(got.triangles) == len(ref.triangles)
            kd = o3d.geometry.KDTreeFlann(got)
            nn = np.array([kd.search_knn_vector_3d(p, 1)[1][0] for p in np.asarray(ref.vertices)])
            assert len(np.unique(nn)) == len(nn)  # one to one
            d = np.linalg.norm(np.asarray(ref.vertices) - np.asarray(got.vertices)[nn], axis=1)
            assert d.max() < 1.7 * 2e-3 * voxel
            same = lambda F: np.unique(np.sort(F, axis=1), axis=0)  # noqa: E731
            assert np.array_equal(same(nn[np.asarray(ref.triangles)]), same(np.asarray(got.triangles)))
            dn = np.abs(np.asarray(ref.vertex_normals) - np.asarray(got.vertex_normals)[nn]).max(1)
            assert np.quantile(dn, 0.99) < 1e-3
            # colours as 8 bits; a vertex on a border has its owning tile's (weld: any tile's)
            assert np.abs(np.asarray(ref.vertex_colors) - np.asarray(got.vertex_colors)[nn]).max() < 3 / 255
        assert counts["clean_triangles"] == len(clean(whole, frac).triangles)
    assert counts["clean_triangles"] > 0.5 * counts["triangles"]  # the surface spans tiles: kept at 0.3


def test_the_tiles_shares_of_the_mesh_made_elsewhere_in_any_order_write_the_same_files(tiny_scene, tmp_path):
    """Pass 1 of the mesh writer handed to a pool (as the merge's Ray tasks do it: each tile read
    back from the `TileStore` folder by `stored_part`, its share left in the scratch folder, the
    answers coming back last tile first) writes byte for byte the files the driver writes alone."""
    import concurrent.futures as cf

    from merger.meshfile import tile_share, write_tile_mesh
    from merger.tsdf import TileStore, fuse_stream, stored_part

    frames, _ = gt_frames(tiny_scene)
    store = TileStore(tmp_path / "tiles", "share-test")
    parts, st = fuse_stream(lambda i: frames[i], len(frames), 0.25, 1.0, 40, 80, store=store)
    assert st["tiles"] >= 4
    T = np.eye(4)
    T[:3, 3] = [100.0, -20.0, 3.0]
    alone = write_tile_mesh(parts, T, tmp_path / "a.ply", tmp_path / "ac.ply", 0.3)
    asked = []

    def pool(p, transform, jobs):
        asked.extend(k for k, _ in jobs)
        with cf.ThreadPoolExecutor(2) as ex:
            futs = [
                (k, ex.submit(tile_share, stored_part(p.store.folder, k), p.boxes[k], p.voxel, transform, d))
                for k, d in jobs
            ]
            for k, f in reversed(futs):
                yield k, f.result()

    spread = write_tile_mesh(parts, T, tmp_path / "b.ply", tmp_path / "bc.ply", 0.3, pool=pool)
    assert asked == list(range(st["tiles"]))
    assert spread == alone and alone["triangles"] > alone["clean_triangles"] > 0
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    assert (tmp_path / "ac.ply").read_bytes() == (tmp_path / "bc.ply").read_bytes()
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".mesh.")]  # no scratch left
