"""The georeference: geodesy against pyproj's own results, EXIF GPS read back, the similarity
fits, a synthetic survey with noisy GPS (and with GPS heights that are noise), the demo's exact
GCPs, and Brighton Beach's real GPS."""

import json

import numpy as np
import pytest
import yaml
from conftest import BRIGHTON
from typer.testing import CliRunner

from core.geodesy import Origin, crs_from_lla, enu_from_lla, lla_from_crs, lla_from_enu, local_similarity, utm_crs
from core.similarity import apply_sim, matrix, robust_umeyama, umeyama
from orchestrator.cli import app

runner = CliRunner()
BRIGHTON_ORIGIN = Origin(46.8427, -91.9935, 180.0)


def rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(deg)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


# --- geodesy -------------------------------------------------------------------------------


def test_enu_agrees_with_pyproj_geocentric_and_geodesic_results():
    from pyproj import Geod, Transformer

    o = BRIGHTON_ORIGIN
    rng = np.random.default_rng(0)
    lat = o.lat + rng.uniform(-0.01, 0.01, 20)
    lon = o.lon + rng.uniform(-0.01, 0.01, 20)
    h = o.height + rng.uniform(-50, 150, 20)
    enu = enu_from_lla(lat, lon, h, o)
    # the textbook ENU: ECEF (PROJ's own) rotated at the origin
    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    X = np.stack(to_ecef.transform(lon, lat, h), -1)
    X0 = np.array(to_ecef.transform(o.lon, o.lat, o.height))
    la, lo = np.deg2rad(o.lat), np.deg2rad(o.lon)
    R = np.array(
        [
            [-np.sin(lo), np.cos(lo), 0],
            [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
            [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)],
        ]
    )
    assert np.abs(enu - (X - X0) @ R.T).max() < 1e-6
    # on the ellipsoid at the origin's height, a horizontal ENU distance is the geodesic one
    _, _, d = Geod(ellps="WGS84").inv(o.lon, o.lat, o.lon + 0.004, o.lat + 0.003)
    e = enu_from_lla(o.lat + 0.003, o.lon + 0.004, o.height, o)[0]
    assert abs(np.hypot(e[0], e[1]) - d) < 0.05  # 400 m: the ENU plane drops 1.3 cm below the ellipsoid
    # back again
    back = lla_from_enu(enu, o)
    assert np.abs(back[:, :2] - np.stack([lat, lon], -1)).max() < 1e-11 and np.abs(back[:, 2] - h).max() < 1e-6


def test_known_points_and_utm_zones():
    # the equator at the prime meridian is (a, 0, 0) in ECEF; one metre up is one metre of ENU up
    o = Origin(0.0, 0.0, 0.0)
    assert np.allclose(enu_from_lla(0.0, 0.0, 1.0, o)[0], [0, 0, 1], atol=1e-9)
    assert utm_crs(46.84, -91.99) == "EPSG:32615"
    assert utm_crs(-33.9, 18.4) == "EPSG:32734"
    # UTM zone 15's central meridian (-93) at the equator: easting 500 km exactly, northing 0
    x = crs_from_lla(np.array([[0.0, -93.0, 10.0]]), "EPSG:32615")[0]
    assert np.allclose(x, [500000.0, 0.0, 10.0], atol=1e-6)
    back = lla_from_crs(crs_from_lla(np.array([[46.84, -91.99, 200.0]]), "EPSG:32615"), "EPSG:32615")
    assert np.allclose(back, [[46.84, -91.99, 200.0]], atol=1e-9)


def test_local_similarity_to_a_projected_crs_is_utms_scale_and_convergence():
    s, R, t = local_similarity(BRIGHTON_ORIGIN, "EPSG:32615")
    assert 0.9995 < s < 1.0005  # UTM's scale factor near its central meridian (0.9996 at it)
    conv = np.degrees(np.arctan2(R[1, 0], R[0, 0]))  # grid convergence: ~ (lon - lon0) sin(lat)
    assert abs(conv - (-91.9935 + 93) * np.sin(np.deg2rad(46.8427))) < 0.01
    assert abs(R[2, 2] - 1) < 1e-6  # heights stay heights (the ENU plane leaves the ellipsoid by 1 mm at 100 m)


# --- similarity fits -----------------------------------------------------------------------


def test_umeyama_recovers_a_similarity_and_the_robust_fit_ignores_gross_outliers():
    rng = np.random.default_rng(1)
    src = rng.normal(0, 10, (60, 3))
    sim = (2.7, rot([1, 2, 3], 40), np.array([5.0, -3, 100]))
    dst = apply_sim(sim, src)
    s, R, t = umeyama(src, dst)
    assert abs(s - 2.7) < 1e-9 and np.allclose(R, sim[1], atol=1e-9) and np.allclose(t, sim[2], atol=1e-8)
    noisy = dst + rng.normal(0, 0.1, dst.shape)
    bad = rng.choice(60, 12, replace=False)
    noisy[bad] += rng.normal(0, 200, (12, 3))
    (s2, R2, t2), inl = robust_umeyama(src, noisy)
    assert abs(s2 - 2.7) < 0.01 and np.allclose(R2, sim[1], atol=0.01)
    assert not inl[bad].any() and inl.sum() >= 44
    assert abs(umeyama(src, noisy)[0] - 2.7) > 0.05  # plain least squares is pulled off


# --- EXIF GPS ------------------------------------------------------------------------------


def _jpeg_with(tmp_path, name, lat, lon, alt, xmp: bytes = b""):
    import cv2
    from PIL import Image

    from core.gps import GPS_IFD, gps_exif, insert_exif

    data = cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))[1].tobytes()
    e = Image.Exif()
    e.get_ifd(GPS_IFD).update(gps_exif(lat, lon, alt))
    data = insert_exif(data, e)
    if xmp:  # an APP1 XMP packet after the EXIF, as DJI writes it
        packet = b"http://ns.adobe.com/xap/1.0/\x00" + xmp
        data = data[:2] + b"\xff\xe1" + (len(packet) + 2).to_bytes(2, "big") + packet + data[2:]
    p = tmp_path / name
    p.write_bytes(data)
    return p


def test_exif_gps_reads_back_what_was_written_south_west_and_below_sea_level(tmp_path):
    from core.gps import positions, read_fix

    f = read_fix(_jpeg_with(tmp_path, "a.jpg", -33.912345, -18.423456, -12.5))
    assert abs(f.lat + 33.912345) < 1e-7 and abs(f.lon + 18.423456) < 1e-7 and abs(f.alt + 12.5) < 1e-4
    assert read_fix(tmp_path / "missing.jpg") is None
    import cv2

    cv2.imwrite(str(tmp_path / "plain.png"), np.zeros((4, 4, 3), np.uint8))
    assert read_fix(tmp_path / "plain.png") is None
    # DJI: heights from the barometer (relative altitude) at the datum of the absolute one
    xmp = b'<x drone-dji:AbsoluteAltitude="+250.10" drone-dji:RelativeAltitude="+50.00"/>'
    p1 = _jpeg_with(tmp_path, "d1.jpg", 46.0, -91.0, 999.0, xmp)
    xmp2 = b'<x drone-dji:AbsoluteAltitude="+252.90" drone-dji:RelativeAltitude="+51.00"/>'
    p2 = _jpeg_with(tmp_path, "d2.jpg", 46.0001, -91.0, 999.0, xmp2)
    lla, have, src = positions([p1, p2])
    assert src == "dji-relative" and have.all()
    assert np.allclose(lla[:, 2], [50.0 + 201.0, 51.0 + 201.0])  # median offset of 200.1 and 201.9


# --- GPS: a synthetic survey -----------------------------------------------------------------


@pytest.fixture(scope="module")
def gps_surveys(tmp_path_factory):
    """The survey generator with EXIF GPS: 2 m noise, and the same with 50 m height noise, its
    model in a tilted, scaled frame as SfM leaves it."""
    from core.survey_scene import SurveySpec, write_survey_scene

    out = {}
    for name, sigma in (("good", (2.0, 2.0)), ("heights", (2.0, 50.0))):
        spec = SurveySpec(
            cameras=36,
            width=640,
            height=480,
            render_width=80,
            gps_sigma=sigma,
            sfm_scale=0.37,
            sfm_tilt_deg=25,
            points=8000,
        )
        d = tmp_path_factory.mktemp(name) / "survey"
        out[name] = (d, write_survey_scene(d, spec, workers=1), spec)
    return out


def _fit(d):
    from core.gps import positions
    from core.scene import load_scene
    from planner.align import estimate_up
    from planner.georef import fit_gps

    sc = load_scene(d / "sparse/0", d / "images")
    lla, hh, src = positions([c.image_path for c in sc.cameras])
    C = np.stack([c.center for c in sc.cameras])
    up = estimate_up(sc.points, C, np.stack([c.forward for c in sc.cameras]))
    return sc, C, fit_gps(C, lla, hh, up, src, np.median(sc.points, 0))


def _truth_error(g, C, info, spec):
    """RMS of the fitted camera positions against the true ones, and the up axis's error (deg)."""
    S = np.array(info["sfm_from_world"])
    Q = S[:3, :3] / np.cbrt(np.linalg.det(S[:3, :3]))
    E = enu_from_lla(*lla_from_enu(np.array(info["centres_world"]), Origin(*spec.geo_origin)).T, g.origin_)
    W = apply_sim((g.scale, np.array(g.sfm_to_world.rotation), np.array(g.sfm_to_world.translation)), C)
    up_err = np.degrees(np.arccos(np.clip(g.up_sfm() @ Q[:, 2], -1, 1)))
    return np.sqrt(((W - E) ** 2).sum(1).mean()), np.sqrt(((W - E)[:, :2] ** 2).sum(1).mean()), up_err


def test_gps_with_2m_noise_recovers_scale_level_and_position(gps_surveys):
    d, info, spec = gps_surveys["good"]
    _, C, g = _fit(d)
    assert g.source == "gps" and g.up == "gps" and g.used == 36
    rms, h, up_err = _truth_error(g, C, info, spec)
    assert abs(g.scale * 0.37 - 1) < 0.02  # metres per SfM unit: 1 / 0.37
    assert rms < 1.0 and up_err < 2.0
    assert 2.0 < g.rms_horizontal_m < 4.0  # the fixes' own noise: 2 m a horizontal axis
    assert abs(g.origin.height - spec.geo_origin[2]) < 2  # the origin is on the ground


def test_gps_heights_that_are_noise_keep_the_scene_level_with_a_warning(gps_surveys):
    d, info, spec = gps_surveys["heights"]
    _, C, g = _fit(d)
    assert g.up == "scene" and "GPS heights disagree" in g.warning
    rms, h, up_err = _truth_error(g, C, info, spec)
    assert up_err < 2.0 and h < 1.0 and abs(g.scale * 0.37 - 1) < 0.02
    # a plain 3D fit of the same fixes tilts it
    from core.gps import positions

    lla, _, _ = positions(sorted((d / "images").rglob("*.jpg")))
    E = enu_from_lla(lla[:, 0], lla[:, 1], lla[:, 2], g.origin_)
    S = np.array(info["sfm_from_world"])
    Q = S[:3, :3] / np.cbrt(np.linalg.det(S[:3, :3]))
    tilt = np.degrees(np.arccos(umeyama(C, E)[1][2] @ Q[:, 2]))
    assert tilt > 5


def test_validate_prints_the_georeference_and_its_warning(gps_surveys, tmp_path):
    d, _, _ = gps_surveys["heights"]
    cfg = tmp_path / "s.yaml"
    cfg.write_text(yaml.safe_dump({"scene": {"colmap": str(d / "sparse/0"), "images": str(d / "images")}}))
    r = runner.invoke(app, ["validate", str(cfg), "--no-decode"])
    assert r.exit_code == 0, r.output
    line = next(l for l in r.output.splitlines() if "georeference: gps" in l)
    assert "36 of 36 photos" in line and "residual RMS" in line and "up from the scene" in line
    assert any("warning: GPS heights disagree" in l for l in r.output.splitlines())
    r = runner.invoke(app, ["validate", str(cfg), "--no-decode", "--set", "scene.georef=off"])
    assert "georeference: none" in r.output


# --- GCPs: the demo scene ------------------------------------------------------------------


def test_demo_gcps_recover_the_exact_geometry_within_a_centimetre(demo_scene_dir):
    from core.scene import load_scene
    from planner.georef import fit_gcps

    sc = load_scene(demo_scene_dir / "sparse/0", demo_scene_dir / "images")
    g = fit_gcps(sc, demo_scene_dir / "gcp_list.txt")
    info = json.loads((demo_scene_dir / "demo.json").read_text())
    T = np.array(info["world_from_untilted"])
    C = np.stack([c.center for c in sc.cameras])
    lla = lla_from_enu((C - T[:3, 3]) @ T[:3, :3], Origin(*info["geo_origin"]))  # the untilted frame is ENU
    E = enu_from_lla(lla[:, 0], lla[:, 1], lla[:, 2], g.origin_)
    W = apply_sim((g.scale, np.array(g.sfm_to_world.rotation), np.array(g.sfm_to_world.translation)), C)
    assert np.abs(W - E).max() < 0.01
    assert g.source == "gcp" and g.crs == "EPSG:2180" and g.used == 8 and len(g.checkpoints) == 8
    assert max(max(c.horizontal_m, c.vertical_m) for c in g.checkpoints) < 0.01
    assert g.rms_m < 0.01


def test_a_gcp_with_a_wrong_pixel_shows_in_its_leave_one_out_error(demo_scene_dir, tmp_path):
    from core.gcp import read_gcps, write_gcps
    from core.scene import load_scene
    from planner.georef import fit_gcps

    crs, gcps = read_gcps(demo_scene_dir / "gcp_list.txt")
    gcps[2].pixels = [(u + 25.0, v) for u, v in gcps[2].pixels[:1]] + gcps[2].pixels[1:]
    write_gcps(tmp_path / "gcp_list.txt", crs, gcps)
    sc = load_scene(demo_scene_dir / "sparse/0", demo_scene_dir / "images")
    g = fit_gcps(sc, tmp_path / "gcp_list.txt")
    worst = max(g.checkpoints, key=lambda c: np.hypot(c.horizontal_m, c.vertical_m))
    assert worst.name == gcps[2].name and np.hypot(worst.horizontal_m, worst.vertical_m) > 0.1
    # validate lists each GCP's checkpoint error: the moved one stands out
    scene = {"colmap": str(demo_scene_dir / "sparse/0"), "images": str(demo_scene_dir / "images")}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump({"scene": {**scene, "gcps": str(tmp_path / "gcp_list.txt")}}))
    r = runner.invoke(app, ["validate", str(tmp_path / "s.yaml"), "--no-decode"])
    rows = {l.split()[0]: float(l.split()[1]) for l in r.output.splitlines() if l.startswith("  ")}
    assert r.exit_code == 0 and len(rows) == 8 and max(rows, key=rows.get) == gcps[2].name, r.output


# --- Brighton Beach: real GPS --------------------------------------------------------------


def test_brighton_gps_georeference_meets_the_issue_checks(tmp_path):
    from pyproj import Geod

    from core.config import load_config
    from core.gps import positions
    from core.scene import scene_from_config
    from planner.georef import georeference

    cfg = tmp_path / "b.yaml"
    cfg.write_text(
        yaml.safe_dump({"scene": {"colmap": str(BRIGHTON / "sparse/0"), "images": str(BRIGHTON / "images")}})
    )
    c = load_config(cfg)
    sc = scene_from_config(c, check_images=False)
    g = georeference(sc, c)
    assert g.source == "gps" and g.up == "gps" and g.used == 18
    lla, _, _ = positions([cam.image_path for cam in sc.cameras])
    E = enu_from_lla(lla[:, 0], lla[:, 1], lla[:, 2], g.origin_)
    C = np.stack([cam.center for cam in sc.cameras])
    W = apply_sim((g.scale, np.array(g.sfm_to_world.rotation), np.array(g.sfm_to_world.translation)), C)
    assert np.sqrt(((W - E) ** 2).sum(1).mean()) < 1.0 and abs(g.rms_m - np.sqrt(((W - E) ** 2).sum(1).mean())) < 1e-6
    fw = np.stack([cam.forward for cam in sc.cameras]).mean(0)
    assert np.degrees(np.arccos(-fw @ g.up_sfm() / np.linalg.norm(fw))) < 2.0
    # a distance in metres through the georeference agrees with the GPS's (the two photos
    # farthest apart: geodesic distance of their fixes, with the height difference)
    D = np.linalg.norm(C[:, None] - C[None], axis=-1)
    i, j = np.unravel_index(np.argmax(D), D.shape)
    _, _, flat = Geod(ellps="WGS84").inv(lla[i, 1], lla[i, 0], lla[j, 1], lla[j, 0])
    gps_d = np.hypot(flat, lla[i, 2] - lla[j, 2])
    assert abs(D[i, j] * g.scale - gps_d) < 1.0 and gps_d > 50
    r = runner.invoke(app, ["validate", str(cfg), "--no-decode"])
    assert "georeference: gps, 18 of 18 photos with GPS, residual RMS 0.4" in r.output


def test_a_georeferenced_plan_levels_on_gps_and_reads_lengths_in_metres(tmp_path):
    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan
    from planner.plan import load_plan

    cfgp = tmp_path / "b.yaml"
    scene = {"colmap": str(BRIGHTON / "sparse/0"), "images": str(BRIGHTON / "images"), "downscale": 4}
    cfgp.write_text(
        yaml.safe_dump({"scene": scene, "partition": {"cells": [2, 1], "v0": 8.0}, "output": str(tmp_path / "run")})
    )
    cfg = load_config(cfgp)
    sc = scene_from_config(cfg, check_images=False)
    p = stage_plan(cfg, sc, cfg.output, quiet=True)
    g = json.loads((cfg.output / "plan" / "georef.json").read_text())
    assert g["source"] == "gps" and set(g["origin"]) == {"lat", "lon", "height"} and g["rms_m"] < 1
    assert np.allclose(load_plan(cfg.output).georef.M, p.world)
    assert abs(p.levels.v0 - 8.0 / p.georef.scale) < 1e-9  # 8 m in SfM units
    assert np.allclose(p.T[2, :3], p.georef.up_sfm(), atol=1e-9)  # the plan's up is the GPS's
    # the outputs' frame: SfM -> ENU is the georeference, the training frame to it a similarity
    M = p.out_from_aligned()
    assert np.allclose(M @ p.T, p.world) and abs(np.cbrt(np.linalg.det(M[:3, :3])) - p.georef.scale) < 1e-9


def test_splats_through_a_similarity_and_back_are_unchanged():
    import torch

    from merger.ply import to_world

    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 4))
    g = {
        "means": torch.tensor(rng.normal(size=(50, 3))),
        "quats": torch.tensor(q / np.linalg.norm(q, axis=1, keepdims=True)),
        "scales": torch.tensor(rng.uniform(0.01, 1, (50, 3))),
        "opacities": torch.tensor(rng.uniform(0, 1, 50)),
        "colors": torch.tensor(rng.uniform(0, 1, (50, 3))),
    }
    M = matrix((8.66, rot([0.3, 0.1, 1], 70), np.array([100.0, -20, 3])))
    w = to_world(g, M)
    assert np.allclose(w["scales"], g["scales"].numpy() * 8.66)
    assert np.allclose(w["means"], g["means"].numpy() @ M[:3, :3].T + M[:3, 3])
    back = to_world(w, np.linalg.inv(M))
    qa, qb = back["quats"], g["quats"].numpy()
    assert np.allclose(np.abs((qa * qb).sum(1)), 1, atol=1e-9)  # the same rotation (q or -q)
    assert np.allclose(back["scales"], g["scales"].numpy()) and np.allclose(back["means"], g["means"].numpy())


# --- a georeferenced run, end to end -------------------------------------------------------


def _distance_to_demo_mesh(info: dict, enu: np.ndarray, origin) -> np.ndarray:
    """Distances (m) of points in ENU at `origin` to the demo's ground truth (built again)."""
    import open3d as o3d

    from core.demo_scene import DemoSpec, build_mesh

    mesh, _, _ = build_mesh(DemoSpec(**info["spec"]))
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    lla = lla_from_enu(np.asarray(enu, float), origin)
    U = enu_from_lla(lla[:, 0], lla[:, 1], lla[:, 2], Origin(*info["geo_origin"]))  # the untilted frame
    return rs.compute_distance(o3d.core.Tensor(U.astype(np.float32))).numpy()


@pytest.mark.slow
def test_a_gcp_georeferenced_run_writes_its_outputs_in_metres_and_in_a_crs(tiny_scene, tmp_path, ray_session):
    import open3d as o3d
    import rasterio
    from conftest import write_config

    from merger.ply import read_ply
    from orchestrator.run import run
    from planner.plan import load_plan

    cfgp = write_config(
        tmp_path / "s.yaml", tiny_scene, tmp_path / "run", scene={"gcps": str(tiny_scene / "gcp_list.txt")}
    )
    run(cfgp, quiet=True)
    rd = tmp_path / "run"
    plan = load_plan(rd)
    info = json.loads((tiny_scene / "demo.json").read_text())
    assert json.loads((rd / "merged" / "georef.json").read_text()) == json.loads(
        (rd / "plan" / "georef.json").read_text()
    )
    m = json.loads((rd / "metrics.json").read_text())
    # frames agree: the PLY renders what the model does, the mesh lies on the GT (precision; a
    # 40-iteration mesh recalls little of a GT whose ground reaches 56 m past the survey)
    assert abs(m["ply_psnr"] - m["psnr"]) < 1.0 and m["mesh"]["precision@tau"] > 0.2, m
    # the PLY and the mesh in east-north-up metres: on the ground truth there
    g = read_ply(rd / "merged" / "gaussians.ply")
    d = _distance_to_demo_mesh(info, g["means"], plan.georef.origin_)
    assert np.median(d) < 0.3, np.median(d)  # 0.11 m measured (a 40-iteration model)
    mesh = o3d.io.read_triangle_mesh(str(rd / "merged" / "mesh_clean.ply"))
    assert np.median(_distance_to_demo_mesh(info, np.asarray(mesh.vertices), plan.georef.origin_)) < 0.4  # 0.21
    # in the GCPs' CRS, minus the offset it states
    r = runner.invoke(app, ["export", str(rd), "--crs", "EPSG:2180"])
    assert r.exit_code == 0 and "EPSG:2180" in r.output, r.output
    c = json.loads((rd / "export" / "crs.json").read_text())
    assert c["crs"] == "EPSG:2180" and {"gaussians.ply", "mesh.ply", "mesh_clean.ply"} <= set(c["files"])
    off = np.array(c["offset"])
    for pts in (
        read_ply(rd / "export" / "gaussians.ply")["means"],
        np.asarray(o3d.io.read_triangle_mesh(str(rd / "export" / "mesh_clean.ply")).vertices),
    ):
        assert np.abs(pts[:, :2]).max() < 1000  # float32 keeps millimetres there
        lla = lla_from_crs(pts + off, "EPSG:2180")
        enu = enu_from_lla(lla[:, 0], lla[:, 1], lla[:, 2], plan.georef.origin_)
        assert np.median(_distance_to_demo_mesh(info, enu, plan.georef.origin_)) < 0.4
    # the orthophoto at the photos' nadir GSD (altitude 28 m, focal 50 px: 0.56 m)
    r = runner.invoke(app, ["export", str(rd), "--format", "ortho", "-q"])
    assert r.exit_code == 0 and "nadir GSD, 0.56" in r.output, r.output
    with rasterio.open(rd / "export" / "dsm.tif") as src:
        assert src.crs.to_epsg() == 32634 and abs(src.res[0] - 0.56) < 0.01
    chk = json.loads((rd / "export" / "ortho.json").read_text())["dsm_vs_points"]
    assert chk["n"] > 500 and chk["median_abs"] < 1.0, chk  # 0.53 m: a 40-iteration model of 64x48 photos
