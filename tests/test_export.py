"""Export conventions a splat viewer depends on: the SH basis (against gsplat's own PyTorch
reference), the PLY's f_rest layout (as 3DGS's loader reshapes it), and the SH fit recovering a
known view-dependent colour."""

import numpy as np
import pytest
import torch

from merger.mesh import default_voxel, mesh_voxel_floor


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_basis_matches_gsplat_reference(degree):
    from gsplat.cuda._torch_impl import _spherical_harmonics

    from merger.sh import eval_sh, n_coeffs

    g = torch.Generator().manual_seed(degree)
    dirs = torch.randn(500, 3, generator=g, dtype=torch.float64) * 3
    coeffs = torch.randn(500, n_coeffs(degree), 3, generator=g, dtype=torch.float64)
    ref = (_spherical_harmonics(degree, dirs, coeffs) + 0.5).clamp_min(0)
    assert torch.allclose(eval_sh(coeffs, dirs), ref, atol=1e-10)


def test_ply_sh_layout_is_what_3dgs_loads(tmp_path):
    """3DGS's loader: f_dc_0..2 is band 0; f_rest_* sorted by index, reshaped (N, 3, B-1): all
    red coefficients first. Read here by property name from the raw file, as it does."""
    from merger.ply import read_ply, write_ply

    rng = np.random.default_rng(0)
    N, B = 7, 16
    sh = rng.normal(size=(N, B, 3))
    g = {
        "means": rng.normal(size=(N, 3)),
        "quats": np.tile([1.0, 0, 0, 0], (N, 1)),
        "scales": np.full((N, 3), 0.1),
        "opacities": np.full(N, 0.5),
        "sh": sh,
    }
    write_ply(tmp_path / "a.ply", g)
    raw = (tmp_path / "a.ply").read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    props = [l.split()[-1].decode() for l in raw[:end].splitlines() if l.startswith(b"property")]
    assert len([p for p in props if p.startswith("f_rest_")]) == 45
    arr = np.frombuffer(raw[end:], "<f4").reshape(N, len(props))
    col = {p: arr[:, i] for i, p in enumerate(props)}
    extra = np.stack([col[f"f_rest_{i}"] for i in range(45)], 1).reshape(N, 3, B - 1)
    assert np.allclose(extra.transpose(0, 2, 1), sh[:, 1:], atol=1e-6)
    assert np.allclose(np.stack([col[f"f_dc_{i}"] for i in range(3)], 1), sh[:, 0], atol=1e-6)
    assert np.allclose(read_ply(tmp_path / "a.ply")["sh"], sh, atol=1e-6)


def test_ply_background_comment_is_skipped_by_ply_readers(tmp_path):
    """The model's background travels as a header comment: Open3D's PLY reader (rply) still
    reads every Gaussian where it lies, and ours gives the colour back."""
    import open3d as o3d

    from merger.ply import read_ply, write_ply

    rng = np.random.default_rng(1)
    g = {
        "means": rng.normal(size=(5, 3)),
        "quats": np.tile([1.0, 0, 0, 0], (5, 1)),
        "scales": np.full((5, 3), 0.1),
        "opacities": np.full(5, 0.5),
        "colors": np.full((5, 3), 0.3),
        "background": np.array([0.25, 0.5, 0.75]),
    }
    write_ply(tmp_path / "a.ply", g)
    head = (tmp_path / "a.ply").read_bytes()[:400].decode(errors="ignore")
    assert "comment background 0.2500 0.5000 0.7500" in head
    pc = o3d.io.read_point_cloud(str(tmp_path / "a.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), g["means"], atol=1e-6)
    np.testing.assert_allclose(read_ply(tmp_path / "a.ply")["background"], [0.25, 0.5, 0.75])
    del g["background"]
    write_ply(tmp_path / "b.ply", g)
    assert read_ply(tmp_path / "b.ply")["background"] is None


class _ToyModel:
    """One anchor, two offsets, colour a known degree-1 function of the view direction."""

    n_offsets = 2

    def __init__(self, true_sh):
        self.xyz = torch.zeros(1, 3)
        self.true = true_sh  # [2, 4, 3]

    def view_colors(self, idx, cam_center):
        from merger.sh import eval_sh

        d = (self.xyz[idx] - cam_center).expand(len(idx), 3)
        return torch.stack([eval_sh(self.true[k][None].expand(len(idx), -1, -1), d) for k in range(2)], 1)


def test_sh_fit_recovers_a_view_dependent_colour():
    from merger.export import Camera, fit_sh
    from merger.sh import eval_sh

    g = torch.Generator().manual_seed(1)
    true = torch.randn(2, 4, 3, generator=g) * 0.1
    true[:, 0] = 0.2
    m = _ToyModel(true)
    cams = []
    for k in range(24):  # cameras on a cone above the anchor
        a = 2 * np.pi * k / 24
        c = torch.tensor([10 * np.cos(a), 10 * np.sin(a), 15.0 + 3 * np.sin(3 * a)], dtype=torch.float32)
        cams.append(Camera(c, torch.eye(4), torch.eye(3), 1, 1))
    import merger.export as ex

    see_all = lambda xyz, cam: torch.ones(len(xyz), dtype=torch.bool)
    orig, ex._sees = ex._sees, see_all
    try:
        # R_world: a 90 degree turn about z between the model's frame and the world's
        R = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
        fitted = fit_sh(m, torch.tensor([0]), cams, torch.tensor([[0.0, 0, -1]]), R, 1, ridge=1e-6)[0]
    finally:
        ex._sees = orig
    # colours the fit predicts on world directions equal the model's for new model-frame views
    for c in (torch.tensor([3.0, -4, 12]), torch.tensor([-6.0, 2, 14])):
        d_model = -c[None]
        want = m.view_colors(torch.tensor([0]), c)[0]
        got = torch.stack([eval_sh(fitted[k][None], d_model @ R.T) for k in range(2)])[:, 0]
        assert torch.allclose(got, want, atol=1e-3), (got, want)


def test_the_ply_written_a_chunk_of_anchors_at_a_time_is_the_whole_blocks(tmp_path, monkeypatch):
    """The export's memory is one chunk of anchors': a block exported 37 anchors at a time, its
    rows streamed through the scratch file, reads back as the block exported whole (every level
    of detail decided per anchor, every SH fit per anchor), in the same order, with its count."""
    import merger.export as ex
    from merger.ply import read_ply, to_world, write_ply, write_ply_parts
    from planner.anchors import Levels
    from worker.model import AnchorModel
    from worker.views import level_fn

    g = torch.Generator().manual_seed(3)
    A = 200
    xyz = torch.rand(A, 3, generator=g) * torch.tensor([20.0, 20.0, 2.0])
    level = torch.randint(0, 3, (A,), generator=g)
    m = AnchorModel(xyz, level, 0.5 / 2.0**level, feat_dim=8, n_offsets=4)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.3)
    cams = []
    for k in range(12):  # a ring of cameras looking down on the block from 15 to 40 m away
        c = torch.tensor([10 + 18 * np.cos(k), 10 + 18 * np.sin(k), 12.0 + 2 * k], dtype=torch.float32)
        R = torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # looking straight down
        vm = torch.eye(4)
        vm[:3, :3], vm[:3, 3] = R, -R @ c
        cams.append(ex.Camera(c, vm, torch.tensor([[40.0, 0, 32], [0, 40, 24], [0, 0, 1]]), 64, 48))
    lv = Levels(v0=0.5, fork=2, K=3, d_min=10.0, d_max=40.0)
    M = np.diag([2.0, 2.0, 2.0, 1.0])
    M[:3, 3] = [100.0, -50.0, 3.0]
    R_world = torch.eye(3)
    whole = ex.export_block(m, cams, level_fn(lv), lv.K, R_world, 3, "auto")
    assert 0 < len(whole["means"]) < A * 4  # the levels of detail dropped some
    write_ply(tmp_path / "whole.ply", to_world(whole, M))
    monkeypatch.setattr(ex, "EXPORT_CHUNK", 37)
    assert len(list(ex.export_chunks(m, cams, level_fn(lv), lv.K, R_world, 3, "auto"))) == -(-A // 37)
    n = write_ply_parts(tmp_path / "parts.ply", ex.block_rows(m, cams, lv, M, 3, "auto"), 45)
    a, b = read_ply(tmp_path / "whole.ply"), read_ply(tmp_path / "parts.ply")
    assert n == len(whole["means"]) == len(b["means"])
    for k in ("means", "quats", "scales", "opacities", "sh"):
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-5, err_msg=k)
    assert not [p for p in tmp_path.iterdir() if p.name not in ("whole.ply", "parts.ply")]  # no scratch left
    with pytest.raises(ValueError, match="f_rest"):  # parts of another SH degree
        write_ply_parts(tmp_path / "bad.ply", ex.block_rows(m, cams, lv, M, 1, "auto"), 45)
    assert not (tmp_path / "bad.ply").exists()


def test_mesh_metrics_score_walls_and_roofs_apart():
    """A box on the ground as ground truth; a reconstruction with roof and ground but no walls:
    the flat faces are recalled, the walls are not, and the overall figure hides it."""
    import open3d as o3d

    from merger.evaluate import face_classes, mesh_metrics

    ground = o3d.geometry.TriangleMesh.create_box(40, 40, 0.01).translate((-20, -20, -0.01))
    box = o3d.geometry.TriangleMesh.create_box(10, 10, 10).translate((-5, -5, 0))
    gt = ground + box
    cls = face_classes(box)
    assert (cls == 0).sum() == 8 and (cls == 1).sum() == 4  # 4 walls, top and bottom
    roof = o3d.geometry.TriangleMesh.create_box(10, 10, 0.01).translate((-5, -5, 10))
    pred = ground + roof
    m = mesh_metrics(pred, gt, np.array([-19.0, -19, -1]), np.array([19.0, 19, 11]), n=20000)
    assert m["n_gt_walls"] > 1000 and m["n_gt_flat"] > 1000
    assert m["recall@tau_walls"] < 0.15  # only samples at the edges
    assert m["recall@tau_flat"] > 0.9 and m["precision@tau_flat"] > 0.9
    assert m["recall@tau"] > m["recall@tau_walls"] + 0.5
    full = mesh_metrics(gt, gt, np.array([-19.0, -19, -1]), np.array([19.0, 19, 11]), n=20000)
    assert full["fscore@tau_walls"] > 0.95 and full["fscore@tau_flat"] > 0.95


def test_nadir_gsd_is_the_photos_height_over_their_focal(tiny_scene, tmp_path):
    """The tiny demo's nadir grid flies 28 m over ground near z = 0 with a 50 px focal: 0.56 m,
    whatever the SfM frame's tilt; obliques are left out; a downscale changes nothing of the
    photos' GSD and doubles the training images'."""
    from conftest import write_config

    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan
    from planner.gsd import nadir_gsd

    for down in (1, 2):
        cfg = load_config(
            write_config(tmp_path / f"s{down}.yaml", tiny_scene, tmp_path / f"r{down}", scene={"downscale": down})
        )
        scene = scene_from_config(cfg)
        plan = stage_plan(cfg, scene, cfg.output, quiet=True)
        assert plan.georef is None and abs(nadir_gsd(scene, plan) - 28.0 / 50.0) < 0.02 * 0.56
        # a training pixel is `down` stored ones: the default TSDF voxel follows it
        train_gsd = nadir_gsd(scene, plan, training=True)
        assert abs(train_gsd - down * 28.0 / 50.0) < 0.02 * 0.56 * down
        assert abs(default_voxel(plan, cfg, scene) - cfg.merge.voxel_gsd * train_gsd) < 1e-9
        cfg.merge.voxel = 0.3  # set: taken as it is
        assert default_voxel(plan, cfg, scene) == 0.3


def test_the_default_voxel_keeps_the_mesh_under_max_triangles(tiny_scene, tmp_path):
    """The triangle floor: a flat 100 x 100 m ground of points is 10,000 m^2; 4.5 triangles per
    voxel^2 under 45,000 triangles means a voxel of at least 1 m; the GSD rule wins when finer
    voxels fit."""
    from conftest import write_config

    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan
    from planner.gsd import nadir_gsd

    xy = np.stack(np.meshgrid(np.arange(0, 100, 0.25), np.arange(0, 100, 0.25)), -1).reshape(-1, 2)
    flat = np.c_[xy, np.zeros(len(xy))]
    assert abs(mesh_voxel_floor(flat, 0.5, 45_000) - 1.0) < 0.01
    assert abs(mesh_voxel_floor(flat, 0.5, 180_000) - 0.5) < 0.01
    cfg = load_config(write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "r"))
    scene = scene_from_config(cfg)
    plan = stage_plan(cfg, scene, cfg.output, quiet=True)
    gsd = cfg.merge.voxel_gsd * nadir_gsd(scene, plan, training=True)
    assert default_voxel(plan, cfg, scene) == gsd  # the tiny scene's mesh is small
    cfg.merge.max_triangles = 50
    assert default_voxel(plan, cfg, scene) > 2 * gsd


def test_a_mesh_past_the_ground_truth_scores_as_the_mesh_cropped_to_it(tiny_scene, tmp_path):
    """eval scores the mesh inside the ground truth's extent: a ground truth of 20 x 20 m (a
    square of ground and a building) against a reconstruction of the same building on 60 x 60 m
    of ground scores as the reconstruction cropped to the square, not by the share of it
    that lies inside the square."""
    import open3d as o3d
    from conftest import write_config

    from core.config import load_config
    from core.scene import scene_from_config
    from merger.evaluate import gt_mesh_metrics, mesh_metrics, survey_box
    from orchestrator.stages import stage_plan
    from planner.align import apply

    cfg = load_config(write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run"))
    scene = scene_from_config(cfg)
    plan = stage_plan(cfg, scene, cfg.output, quiet=True)
    c = np.median(apply(plan.T, scene.points), 0)  # the survey's middle, on the ground (aligned frame)

    def site(half: float):
        m = o3d.geometry.TriangleMesh.create_box(2 * half, 2 * half, 0.01).translate(c + [-half, -half, -0.01])
        return m + o3d.geometry.TriangleMesh.create_box(4, 4, 6).translate(c + [-2, -2, 0])

    for name, half in (("gt", 10.0), ("past", 30.0), ("cut", 10.0)):
        o3d.io.write_triangle_mesh(str(tmp_path / f"{name}.ply"), site(half).transform(np.linalg.inv(plan.T)))
    past = gt_mesh_metrics(tmp_path / "gt.ply", tmp_path / "past.ply", plan, scene)
    cut = gt_mesh_metrics(tmp_path / "gt.ply", tmp_path / "cut.ply", plan, scene)
    for k in ("tau", "1gsd", "0.5gsd", "0.25gsd"):
        for m in ("precision", "recall", "fscore"):
            assert abs(past[f"{m}@{k}"] - cut[f"{m}@{k}"]) < 0.02, (m, k, past[f"{m}@{k}"], cut[f"{m}@{k}"])
    assert past["fscore@0.5gsd"] > 0.95 and abs(past["gsd"] - 0.56) < 0.02
    assert past["threshold@0.5gsd"] == 0.5 * past["gsd"]
    # cropped to the survey area alone, the ground past the square counted against it
    lo, hi = survey_box(plan, scene)
    uncropped = mesh_metrics(site(30.0), site(10.0), lo, hi)
    assert uncropped["precision@tau"] < 0.5 < past["precision@tau"], (uncropped["precision@tau"], past["precision@tau"])
