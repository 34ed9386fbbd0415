"""The orthophoto and elevation model: the orthographic EWA projection against gsplat's own and
against a perspective camera far away, its planar depth on a slope, tiling that changes nothing,
and the demo scene's orthophoto and DSM (written by `export --format ortho` as GeoTIFFs read
back with rasterio) against a straight-down ray cast of its ground-truth mesh."""

import json
import math

import numpy as np
import pytest
import torch
from conftest import write_config
from typer.testing import CliRunner

from orchestrator.cli import app
from worker.render import rasterize
from worker.render.rasterize import project

runner = CliRunner()


def blob(N=400, seed=0, dtype=torch.float64, size=10.0):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(N, 3, generator=g, dtype=dtype) * torch.tensor([size, size, 2.0], dtype=dtype)
    quats = torch.randn(N, 4, generator=g, dtype=dtype)
    scales = torch.exp(torch.randn(N, 3, generator=g, dtype=dtype) * 0.4 + math.log(0.25))
    opac = torch.sigmoid(torch.randn(N, generator=g, dtype=dtype) + 1)
    cols = torch.rand(N, 3, generator=g, dtype=dtype)
    return means, quats, scales, opac, cols


def down_view(x0, y1, height, dtype=torch.float64):
    """A camera looking straight down from `height` whose x_cam = x - x0, y_cam = y1 - y."""
    return torch.tensor([[1.0, 0, 0, -x0], [0, -1.0, 0, y1], [0, 0, -1.0, height], [0, 0, 0, 1]], dtype=dtype)


def psnr(a, b):
    return -10 * math.log10(float(((a - b) ** 2).mean()) + 1e-12)


def test_orthographic_projection_matches_gsplats_ortho_camera():
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    means, quats, scales, _, _ = blob(300, seed=1)
    V = down_view(-1.0, 11.0, 20.0)
    K = torch.tensor([[5.0, 0, 3.0], [0, 5.0, 2.0], [0, 0, 1]], dtype=torch.float64)
    m2, cn, d, r, _, _ = project(means, quats, scales, V, K, 64, 64, ortho=True)
    cov, _ = _quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False, triu=False)
    rr, rm2, rd, rcn, _ = _fully_fused_projection(means, cov, V[None], K[None], 64, 64, camera_model="ortho")
    vis = (r > 0).all(-1)
    assert vis.sum() > 200 and torch.equal(r, rr[0].int())
    assert torch.allclose(m2[vis], rm2[0][vis], atol=1e-10) and torch.allclose(cn[vis], rcn[0][vis], rtol=1e-9)
    assert torch.allclose(d, rd[0])


def test_orthographic_render_is_a_perspective_camera_far_away():
    """Looking down from 2 km with the focal that keeps the pixel size, a pinhole camera sees
    what the orthographic one does: the same colours, alpha and planar depth."""
    means, quats, scales, opac, cols = blob(400, seed=2, dtype=torch.float64)
    W = H = 64
    gsd, far = 10.0 / W, 2000.0
    V = down_view(0.0, 10.0, far)
    Ko = torch.tensor([[1 / gsd, 0, 0], [0, 1 / gsd, 0], [0, 0, 1]], dtype=torch.float64)
    o = rasterize(means, quats, scales, opac, cols, V, Ko, W, H, ortho=True)
    # the pinhole: centred, x_cam / z * f + W/2 = x_cam / gsd at z = far - 1 (the blob's middle)
    Vp = V.clone()
    Vp[0, 3], Vp[1, 3] = -5.0, 5.0
    f = (far - 1.0) / gsd
    Kp = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float64)
    p = rasterize(means, quats, scales, opac, cols, Vp, Kp, W, H)
    assert o.alpha.max() > 0.95 and o.alpha.min() < 0.5  # overlap and gaps
    assert psnr(o.image, p.image) > 40 and psnr(o.alpha, p.alpha) > 40
    m = (o.alpha[..., 0] > 0.5) & (p.alpha[..., 0] > 0.5)
    assert (o.depth[..., 0][m] - p.depth[..., 0][m]).abs().median() < 2e-3  # of depths around 2,000


def test_orthographic_gradients_by_finite_differences():
    means, quats, scales, opac, cols = blob(10, seed=4, size=3.0)
    V = down_view(0.0, 3.0, 10.0)
    K = torch.tensor([[6.0, 0, 0], [0, 6.0, 0], [0, 0, 1]], dtype=torch.float64)
    tgt = torch.rand(18, 18, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def f(m, q, s, o, c):
        out = rasterize(m, q, s, o, c, V, K, 18, 18, ortho=True)
        return ((out.image - tgt) ** 2).sum() + out.alpha.sum() + 0.1 * (out.plane_dist**2).sum()

    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, cols)]
    assert torch.autograd.gradcheck(f, leaves, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_orthographic_planar_depth_recovers_a_slope_exactly():
    """Flat Gaussians on z = 1 + 0.4 x - 0.2 y seen straight down: height = top - depth."""
    g = torch.Generator().manual_seed(3)
    N = 4000
    xy = torch.rand(N, 2, generator=g, dtype=torch.float64) * 8
    z = 1 + 0.4 * xy[:, 0] - 0.2 * xy[:, 1]
    n = torch.tensor([-0.4, 0.2, 1.0], dtype=torch.float64)
    n = n / n.norm()
    axis = torch.linalg.cross(torch.tensor([0, 0, 1.0], dtype=torch.float64), n)
    ang = torch.asin(axis.norm())
    axis = axis / axis.norm()
    q = torch.cat([torch.cos(ang / 2)[None], torch.sin(ang / 2) * axis]).repeat(N, 1)
    scales = torch.tensor([0.15, 0.15, 1e-4], dtype=torch.float64).repeat(N, 1)
    top, gsd = 30.0, 0.125
    V = down_view(0.0, 8.0, top)
    K = torch.tensor([[1 / gsd, 0, 0], [0, 1 / gsd, 0], [0, 0, 1]], dtype=torch.float64)
    out = rasterize(torch.cat([xy, z[:, None]], 1), q, scales, torch.full((N,), 0.8, dtype=torch.float64),
                    torch.ones(N, 1, dtype=torch.float64), V, K, 64, 64, ortho=True)  # fmt: skip
    c = (torch.arange(64, dtype=torch.float64) + 0.5) * gsd
    X, Y = c[None, :].expand(64, 64), 8.0 - c[:, None].expand(64, 64)
    true = 1 + 0.4 * X - 0.2 * Y
    m = out.alpha[..., 0] > 0.9
    assert m.float().mean() > 0.8
    assert (top - out.depth[..., 0] - true).abs()[m].max() < 1e-6


# --- the demo scene, end to end through `export --format ortho` -----------------------------


@pytest.fixture(scope="module")
def oracle_run(tiny_scene, tmp_path_factory):
    """A GCP-georeferenced plan of the tiny demo scene whose merged/gaussians.ply is the exact
    ground truth as splats: (config path, run folder, plan)."""
    from conftest import TINY

    from core.config import load_config
    from core.demo_scene import DemoSpec, gt_splats
    from core.scene import scene_from_config
    from merger.ply import write_ply
    from orchestrator.stages import stage_plan

    tmp = tmp_path_factory.mktemp("ortho")
    cfgp = write_config(tmp / "s.yaml", tiny_scene, tmp / "run", scene={"gcps": str(tiny_scene / "gcp_list.txt")})
    cfg = load_config(cfgp)
    plan = stage_plan(cfg, scene_from_config(cfg), cfg.output, quiet=True)
    assert plan.georef is not None and plan.georef.source == "gcp"
    g = gt_splats(DemoSpec(**TINY), plan.georef.origin_, half=34.0, spacing=0.3)
    (cfg.output / "merged").mkdir(parents=True)
    write_ply(cfg.output / "merged" / "gaussians.ply", g)
    return cfgp, cfg.output, plan


def test_demo_orthophoto_and_dsm_match_the_ground_truth_seen_straight_down(oracle_run, tiny_scene):
    import rasterio
    from conftest import TINY

    from core.demo_scene import DemoSpec, gt_ortho

    cfgp, run, plan = oracle_run
    r = runner.invoke(app, ["export", str(run), "--format", "ortho", "--gsd", "0.5", "--config", str(cfgp), "-q"])
    assert r.exit_code == 0, r.output
    assert "EPSG:32634" in r.output and "dsm.tif" in r.output and "median |dz|" in r.output
    with rasterio.open(run / "export" / "ortho.tif") as o, rasterio.open(run / "export" / "dsm.tif") as d:
        for src in (o, d):  # georeferenced Cloud-Optimised GeoTIFFs at the pixel size asked for
            assert src.crs.to_epsg() == 32634 and np.allclose(src.res, (0.5, 0.5))
            assert src.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG" and src.profile["tiled"]
        assert o.count == 4 and o.dtypes[0] == "uint8" and d.dtypes[0] == "float32" and d.nodata == -9999
        assert o.width >= 100 and (o.width, o.height) == (d.width, d.height) and o.transform == d.transform
        rgba, dsm, tf, w, h = o.read(), d.read(1), o.transform, o.width, o.height
    gt_rgb, gt_z = gt_ortho(DemoSpec(**TINY), tf.c, tf.f, tf.a, w, h, "EPSG:32634")
    # where the oracle covers (its splats reach 34 m from the centre), the picture and heights
    # are the ground truth's
    a = rgba[3] / 255.0
    inner = a > 0.99
    assert inner.mean() > 0.5
    img = np.moveaxis(rgba[:3], 0, -1) / 255.0
    score = psnr(torch.tensor(img[inner]), torch.tensor(gt_rgb[inner]))
    print(
        f"orthophoto PSNR {score:.2f} dB, DSM median |dz| {np.median(np.abs(dsm - gt_z)[inner & (dsm != -9999)]):.4f}"
    )
    assert score > 25, score
    dz = np.abs(dsm - gt_z)[inner & (dsm != -9999)]
    assert np.median(dz) < 0.05 and np.mean(dz < 0.5) > 0.95, (np.median(dz), np.mean(dz < 0.5))
    info = json.loads((run / "export" / "ortho.json").read_text())
    assert info["crs"] == "EPSG:32634" and info["gsd"] == 0.5 and info["dsm_vs_points"]["median_abs"] < 0.1
    assert (run / "export" / "ortho_dsm.jpg").stat().st_size > 1000


def test_tiles_change_nothing(oracle_run, tiny_scene):
    """Rendered in 48-pixel tiles or in one, the rasters are the same (a splat across a tile
    border is in both tiles)."""
    import rasterio

    from core.config import load_config
    from core.scene import scene_from_config
    from merger.ortho import write_ortho
    from planner.align import apply

    cfgp, run, plan = oracle_run
    scene = scene_from_config(load_config(cfgp), check_images=False)
    pts = apply(plan.world, scene.points)
    outs = []
    for tile, name in ((48, "small"), (4096, "one")):
        info = write_ortho(run / "merged" / "gaussians.ply", plan, pts, run / name, 1.0, tile_px=tile)
        with rasterio.open(info["ortho"]) as o, rasterio.open(info["dsm"]) as d:
            outs.append((o.read().astype(int), d.read(1)))
    assert info["size"][0] > 48 and info["size"][1] > 48  # several tiles each way
    assert np.abs(outs[0][0] - outs[1][0]).max() <= 1
    same = (outs[0][1] != -9999) == (outs[1][1] != -9999)
    assert same.mean() > 0.999 and np.abs(outs[0][1] - outs[1][1])[outs[0][1] != -9999].max() < 1e-3


def test_ortho_export_refuses_bad_options_in_one_line(oracle_run):
    cfgp, run, _ = oracle_run
    before = {f: f.stat().st_mtime_ns for f in run.rglob("*") if f.is_file()}
    for args, needle in (
        (["--crs", "EPSG:4326"], "not a projected CRS"),
        (["--crs", "EPSG:999999"], "--crs"),
        (["--gsd", "0"], "--gsd"),
        (["--format", "tiff"], "--format"),
    ):
        r = runner.invoke(app, ["export", str(run), "--format", "ortho", "--config", str(cfgp), "-q", *args])
        assert r.exit_code == 2 and needle in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert {f: f.stat().st_mtime_ns for f in run.rglob("*") if f.is_file()} == before  # nothing written


def test_without_a_georeference_the_orthophoto_is_in_the_aligned_frame_with_a_warning(tiny_scene, tmp_path):
    import rasterio
    from conftest import TINY

    from core.config import load_config
    from core.demo_scene import DemoSpec, gt_splats
    from core.geodesy import Origin
    from core.scene import scene_from_config
    from merger.ply import to_world, write_ply
    from orchestrator.stages import stage_plan

    cfgp = write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run")
    cfg = load_config(cfgp)
    plan = stage_plan(cfg, scene_from_config(cfg), cfg.output, quiet=True)
    assert plan.georef is None
    spec = DemoSpec(**TINY)
    T = np.array(json.loads((tiny_scene / "demo.json").read_text())["world_from_untilted"])
    g = to_world(gt_splats(spec, Origin(*spec.geo_origin), 34.0, 0.4), T)  # the SfM model's frame
    (cfg.output / "merged").mkdir()
    write_ply(cfg.output / "merged" / "gaussians.ply", g)
    r = runner.invoke(app, ["export", str(cfg.output), "--format", "ortho", "--config", str(cfgp), "-q"])
    assert r.exit_code == 0 and "no georeference" in r.output and "no CRS" in r.output, r.output
    with rasterio.open(cfg.output / "export" / "dsm.tif") as d:
        assert d.crs is None and abs(d.res[0] - 0.56) < 0.02
        dsm = d.read(1)
    info = json.loads((cfg.output / "export" / "ortho.json").read_text())
    assert info["covered"] > 0.8 and info["dsm_vs_points"]["median_abs"] < 0.05, info
    assert (dsm != -9999).mean() > 0.8
