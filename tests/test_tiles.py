"""3D Tiles of the Gaussians: SPZ read back by the decoder CesiumJS ships, every glb through the
Khronos glTF-Validator, the level-of-detail tree against the model's levels, the tileset on the
globe where the photos' GPS says, and CesiumJS in headless Chromium rendering a held-out view
as our renderer does."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import BRIGHTON, ROOT, write_config
from typer.testing import CliRunner

from orchestrator.cli import app

runner = CliRunner()
WEB = ROOT / "web"
HAVE_NODE = shutil.which("node") is not None and (WEB / "node_modules" / "cesium").is_dir()
needs_node = pytest.mark.skipif(not HAVE_NODE, reason="node and web/node_modules (make setup: npm ci in web/)")


def node(script: str, *args) -> list[dict]:
    r = subprocess.run(["node", script, *map(str, args)], cwd=WEB, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return [json.loads(line) for line in r.stdout.splitlines() if line.strip()]


def random_splats(n: int, degree: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return {
        "means": rng.uniform(-500, 500, (n, 3)),
        "quats": q / np.linalg.norm(q, axis=1, keepdims=True),
        "scales": np.exp(rng.uniform(-6, 2, (n, 3))),
        "opacities": rng.uniform(0.01, 0.99, n),
        "sh": np.concatenate(
            [rng.uniform(-1.5, 1.5, (n, 1, 3)), rng.uniform(-0.9, 0.9, (n, (degree + 1) ** 2 - 1, 3))], 1
        ),
    }


# --- SPZ and SH ----------------------------------------------------------------------------------


@needs_node
def test_spz_reads_back_through_the_decoder_cesium_ships(tmp_path):
    from merger.spz import pack, unpack

    g = random_splats(300, 3)
    qxyzw = g["quats"][:, [1, 2, 3, 0]]
    blob = pack(g["means"], qxyzw, g["scales"], g["opacities"], g["sh"])
    (tmp_path / "a.spz").write_bytes(blob)
    d = node("spz_decode.mjs", tmp_path / "a.spz")[0]
    ours = unpack(blob)
    assert d["numPoints"] == 300 and d["shDegree"] == 3 and not d["antialiased"]  # classic 3DGS, as we render
    P = np.array(d["positions"]).reshape(-1, 3)
    assert np.abs(P - g["means"]).max() <= 0.5 / 8192 + 1e-6  # 13 fractional bits for +-500, no change of axes
    assert np.allclose(P, ours["means"], atol=1e-6)
    assert np.allclose(np.array(d["alphas"]), g["opacities"], atol=0.5 / 255 + 1e-6)
    assert np.allclose(np.array(d["scales"]).reshape(-1, 3), g["scales"], rtol=np.expm1(1 / 32) + 1e-4)
    # rotations: the same Gaussians (covariances), within 8-bit quaternions
    import torch

    from worker.render import quat_to_rotmat

    Q = np.array(d["rotations"]).reshape(-1, 4)
    assert np.allclose(Q, ours["quats_xyzw"], atol=1e-5)
    cov = lambda q_wxyz, s: (lambda R: R @ (s[:, :, None] ** 2 * R.transpose(0, 2, 1)))(
        quat_to_rotmat(torch.as_tensor(q_wxyz)).numpy()
    )
    a, b = cov(g["quats"], g["scales"]), cov(Q[:, [3, 0, 1, 2]], g["scales"])
    rel = np.linalg.norm(a - b, axis=(1, 2)) / np.linalg.norm(a, axis=(1, 2))
    assert rel.max() < 0.1 and np.median(rel) < 0.02
    # colours as CesiumJS uses them: 0.5 + C0 * DC, the higher bands as stored
    assert np.allclose(np.array(d["colors"]).reshape(-1, 3), 0.5 + 0.28209479 * ours["sh"][:, 0], atol=5e-4)
    assert np.abs(np.array(d["colors"]).reshape(-1, 3) - (0.5 + 0.28209479 * g["sh"][:, 0])).max() < 0.01
    S = np.array(d["sh"]).reshape(300, 15, 3)
    assert np.abs(S - g["sh"][:, 1:]).max() <= 0.5 / 128 + 1e-6 and np.allclose(S, ours["sh"][:, 1:], atol=1e-6)


def test_spz_refuses_positions_it_cannot_hold():
    from merger.spz import MAX_ABS, pack

    g = random_splats(4, 0)
    g["means"][0, 0] = MAX_ABS + 1
    with pytest.raises(ValueError, match="within"):
        pack(g["means"], g["quats"], g["scales"], g["opacities"], g["sh"])


def test_sh_rotated_to_gltf_axes_gives_the_same_colours():
    import torch

    from merger.sh import eval_sh
    from merger.tiles import GLTF_FROM_TILE, rotate_sh

    g = random_splats(200, 3, seed=1)
    d = np.random.default_rng(2).normal(size=(200, 3))
    R = GLTF_FROM_TILE
    a = eval_sh(torch.as_tensor(g["sh"]), torch.as_tensor(d))
    b = eval_sh(torch.as_tensor(rotate_sh(g["sh"], R)), torch.as_tensor(d @ R.T))  # the same ray in glTF axes
    assert torch.allclose(a, b, atol=1e-9)
    assert not torch.allclose(a, eval_sh(torch.as_tensor(g["sh"]), torch.as_tensor(d @ R.T)), atol=1e-3)


# --- a trained, merged run -> tileset --------------------------------------------------------------


@pytest.fixture(scope="module")
def merged_run(tiny_scene, tmp_path_factory):
    """A GCP-georeferenced 2-block run of the tiny scene, trained briefly and merged (model.pt,
    gaussians.ply, meshes): (config path, run folder)."""
    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_merge, stage_plan
    from worker.train import train_block

    tmp = tmp_path_factory.mktemp("tiles")
    cfgp = write_config(
        tmp / "s.yaml",
        tiny_scene,
        tmp / "run",
        scene={"gcps": str(tiny_scene / "gcp_list.txt")},
        train={"iterations": 40, "densify_every": 20, "densify_from": 0.2, "multiview_from": 0.9},
    )
    cfg = load_config(cfgp)
    scene = scene_from_config(cfg)
    plan = stage_plan(cfg, scene, cfg.output, quiet=True)
    for b in plan.blocks:
        train_block(cfg.output / "plan", b.id, scene, cfg, cfg.output / "blocks" / str(b.id))
    stage_merge(cfg, scene, plan, cfg.output, quiet=True)
    return cfgp, cfg.output


@pytest.fixture(scope="module")
def tileset(merged_run):
    cfgp, run = merged_run
    r = runner.invoke(
        app, ["export", str(run), "--format", "3dtiles", "--config", str(cfgp), "-q", "--tile-size", "1000"]
    )
    assert r.exit_code == 0, r.output
    assert "Gaussians in" in r.output and "view" in r.output
    return run / "export" / "3dtiles"


def tiles_of(d: Path):
    from merger.tiles import walk

    ts = json.loads((d / "tileset.json").read_text())
    return ts, list(walk(ts))


def glb_json(path: Path) -> dict:
    import pygltflib

    return json.loads(pygltflib.GLTF2.load_binary(path).to_json())


def test_tileset_follows_the_models_levels_and_cells(merged_run, tileset):
    from core.config import load_config
    from core.geodesy import ecef_from_enu
    from core.scene import scene_from_config
    from merger.export import export_merged, training_cameras
    from merger.merge import load_merged
    from merger.spz import unpack
    from merger.tiles import GLTF_FROM_TILE, json_matrix, walk
    from planner.plan import load_plan

    cfgp, run = merged_run
    cfg = load_config(cfgp)
    plan = load_plan(run)
    ts, tiles = tiles_of(tileset)
    assert ts["asset"]["version"] == "1.1"
    assert "KHR_gaussian_splatting" in ts["extensions"]["3DTILES_content_gltf"]["extensionsRequired"]
    # the root stands at the georeference's origin, east-north-up
    M = json_matrix(ts["root"]["transform"])
    E = ecef_from_enu(plan.georef.origin_)
    local = np.linalg.inv(E) @ M  # what is left is the root's own offset in east-north-up metres
    assert np.allclose(local[:3, :3], np.eye(3), atol=1e-9) and np.linalg.norm(local[:3, 3]) < 100
    # every Gaussian of every level once, each level where the model has it
    merged = load_merged(run / "merged" / "model.pt", cfg)
    scene = scene_from_config(cfg, check_images=False)
    cams = training_cameras(scene, plan, cfg)
    want = export_merged(merged, cams, plan.out_from_aligned(), 3, "finest")
    lv_want = np.bincount(want["level"].numpy(), minlength=plan.lv().K)
    lv_got = np.zeros_like(lv_want)
    for t, _ in tiles:
        assert all(c["geometricError"] <= t["geometricError"] + 1e-9 for c in t.get("children", []))
        if "content" not in t:
            continue
        name = t["content"]["uri"]
        l = int(name.rsplit("_L", 1)[1].split(".")[0])
        g = glb_json(tileset / name)
        n = g["accessors"][0]["count"]
        lv_got[l] += n
        assert t["refine"] == "ADD"
        # the finest level's tiles have nothing finer to refine to; the others refine at their level's error
        assert (t["geometricError"] == 0) == (not t.get("children"))
        # the content inside the tile's box (positions relative to the tile, glTF's y up -> z up)
        import pygltflib

        blob = pygltflib.GLTF2.load_binary(tileset / name).binary_blob()
        s = unpack(blob[: g["bufferViews"][0]["byteLength"]])
        assert len(s["means"]) == n
        p_tile = s["means"] @ GLTF_FROM_TILE  # (x, z, -y) back to (x, y, z)
        box = np.array(t["boundingVolume"]["box"])
        half = np.abs(box[3:].reshape(3, 3)).sum(0)
        assert (np.abs(p_tile - box[:3]) <= half + 1e-3).all()
        # children hold finer levels (or the same level split in quadrants)
        for c in t.get("children", []):
            for d, _ in walk({"root": c}):
                if "content" in d:
                    assert int(d["content"]["uri"].rsplit("_L", 1)[1].split(".")[0]) > l
    assert (lv_got == lv_want).all() and lv_got.sum() == len(want["level"])
    assert (lv_want > 0).sum() >= 2  # the test means something: more than one level
    # one subtree per plan cell
    cells = {t["content"]["uri"].split("/")[1].split("_")[0] for t, _ in tiles if "content" in t}
    assert cells == {f"c{i}" for i in range(len(plan.blocks))}


@needs_node
def test_every_glb_passes_the_khronos_validator(tileset):
    files = sorted((tileset / "tiles").glob("*.glb")) + sorted((tileset / "mesh").glob("*.glb"))
    assert len(files) > 4 and any(f.parent.name == "mesh" for f in files)
    reports = node("validate.mjs", *files)
    assert len(reports) == len(files)
    for r in reports:
        assert r["errors"] == 0 and r["warnings"] == 0, r
    splat = [r for r in reports if "/tiles/" in r["file"]][0]
    assert any(
        "KHR_gaussian_splatting" in m for m in splat["messages"]
    )  # it saw the extension (and says it cannot check it)


def test_mesh_tileset_holds_the_merged_mesh(merged_run, tileset):
    import open3d as o3d

    _, run = merged_run
    m = o3d.io.read_triangle_mesh(str(run / "merged" / "mesh_clean.ply"))
    ts = json.loads((tileset / "mesh" / "tileset.json").read_text())
    n = 0
    for c in ts["root"]["children"]:
        g = glb_json(tileset / "mesh" / c["content"]["uri"])
        n += g["accessors"][g["meshes"][0]["primitives"][0]["indices"]]["count"] // 3
        assert g["meshes"][0]["primitives"][0].get("mode", 4) == 4  # triangles
    assert n == len(m.triangles) > 0
    # on the globe where the Gaussians are: both roots are the same east-north-up frame, offset
    from merger.tiles import json_matrix

    E = np.asarray(json.loads((tileset / "viewer.json").read_text())["transform"]).reshape(4, 4).T
    for t in (ts, json.loads((tileset / "tileset.json").read_text())):
        local = np.linalg.inv(E) @ json_matrix(t["root"]["transform"])
        assert np.allclose(local[:3, :3], np.eye(3), atol=1e-9) and np.linalg.norm(local[:3, 3]) < 100


def test_export_3dtiles_without_a_model_fails_in_one_line_and_keeps_the_old_tileset(merged_run, tileset, tmp_path):
    cfgp, run = merged_run
    copy = tmp_path / "run"
    shutil.copytree(run / "plan", copy / "plan")
    shutil.copytree(tileset, copy / "export" / "3dtiles")
    before = (copy / "export" / "3dtiles" / "tileset.json").read_bytes()
    r = runner.invoke(app, ["export", str(copy), "--format", "3dtiles", "--config", str(cfgp)])
    assert r.exit_code == 2 and "no merged model" in r.output and len(r.output.strip().splitlines()) == 1
    assert (copy / "export" / "3dtiles" / "tileset.json").read_bytes() == before
    r = runner.invoke(app, ["view", str(copy), "--tiles", "--tiles-dir", str(tmp_path / "nothing")])
    assert r.exit_code != 0 and "export RUN --format 3dtiles" in r.output


# --- on the map: Brighton Beach's GPS -------------------------------------------------------------


def test_brighton_tileset_stands_where_the_photos_gps_says(tmp_path):
    """The real flight, georeferenced by its DJI GPS: the photos placed through the tileset's root
    transform land on their GPS fixes, and the model lies below them."""
    from pyproj import Transformer

    from core.config import load_config
    from core.gps import positions
    from core.scene import scene_from_config
    from merger.ply import write_ply
    from merger.tiles import export_run, json_matrix, walk
    from orchestrator.stages import stage_plan
    from planner.align import apply

    scene = {"colmap": str(BRIGHTON / "sparse/0"), "images": str(BRIGHTON / "images"), "downscale": 4}
    cfgp = tmp_path / "b.yaml"
    cfgp.write_text(yaml.safe_dump({"scene": scene, "partition": {"cells": [2, 1]}, "output": str(tmp_path / "run")}))
    cfg = load_config(cfgp)
    sc = scene_from_config(cfg, check_images=False)
    plan = stage_plan(cfg, sc, cfg.output, quiet=True)
    assert plan.georef is not None and plan.georef.source == "gps"
    # the SfM points as small splats stand in for a trained model
    P = apply(plan.world, sc.points)
    n = len(P)
    (cfg.output / "merged").mkdir(parents=True)
    write_ply(
        cfg.output / "merged" / "gaussians.ply",
        {
            "means": P,
            "quats": np.tile([1.0, 0, 0, 0], (n, 1)),
            "scales": np.full((n, 3), 0.2),
            "opacities": np.full(n, 0.9),
            "colors": sc.colors / 255.0,
        },
    )
    info = export_run(cfg.output, cfg, sc, plan, tmp_path / "tiles")
    assert info["georeferenced"] and info["splats"] == n
    ts = json.loads((tmp_path / "tiles" / "tileset.json").read_text())
    meta = json.loads((tmp_path / "tiles" / "viewer.json").read_text())
    M = np.asarray(meta["transform"]).reshape(4, 4).T
    assert np.allclose(M[:3, :3], json_matrix(ts["root"]["transform"])[:3, :3])
    to_ecef = Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84"
    )
    lla, _, _ = positions([c.image_path for c in sc.cameras])
    gps = np.stack(to_ecef.transform(lla[:, 1], lla[:, 0], lla[:, 2]), -1)
    placed = np.stack([M[:3, :3] @ c["center"] + M[:3, 3] for c in meta["cameras"]])
    err = np.linalg.norm(placed - gps, axis=1)
    assert err.max() < 20.0 and np.sqrt((err**2).mean()) < 1.0  # the georeference's 0.43 m RMS
    # the model's boxes (in ECEF through every tile's transform) lie under the photos, within the flight's footprint
    up = M[:3, 2]
    centres = np.stack(
        [T[:3, :3] @ np.array(t["boundingVolume"]["box"][:3]) + T[:3, 3] for t, T in walk(ts) if "content" in t]
    )
    assert ((centres - gps.mean(0)) @ up).max() < 0  # below the drone
    flat = lambda x: x - np.outer(x @ up, up)
    assert (
        np.linalg.norm(flat(centres.mean(0) - gps.mean(0)))
        < 20.0 + np.linalg.norm(flat(gps - gps.mean(0)), axis=1).max()
    )


# --- CesiumJS in a real browser --------------------------------------------------------------------


def cesium_vs_ours(d: Path, cam: dict, g: dict, scale: int, out: Path) -> tuple[float, float, list]:
    """`view --tiles`' page in headless Chromium with Cesium's camera at `cam` (a pose from the
    tileset's viewer.json), its screenshot at `scale` x the photo's size against our render of
    the splats `g` (tileset frame) there: (PSNR, PSNR where our render covers the pixel, the
    page's errors). Both images go to `out`."""
    import browser
    import cv2

    from merger.export import render_splats
    from orchestrator.tiles_view import read_meta, serve

    W, H = scale * cam["width"], scale * cam["height"]
    srv, url = serve(d, read_meta(d))
    flags = [f for f in browser.FLAGS if not f.startswith("--window-size")] + [f"--window-size={W},{H}"]
    try:
        with browser.Browser(flags) as b:
            s = b.open("about:blank")
            b.call("Runtime.enable", session=s)
            b.call("Network.enable", session=s)
            b.call(
                "Emulation.setDeviceMetricsOverride", session=s, width=W, height=H, deviceScaleFactor=1, mobile=False
            )
            b.call("Page.navigate", session=s, url=url + "?clean=1&sse=1")
            t0 = time.time()
            while (
                not b.evaluate(s, "!!(window.giga && (giga.loaded || giga.errors.length))") and time.time() - t0 < 120
            ):
                time.sleep(0.5)
            assert b.evaluate(s, "giga.loaded"), b.evaluate(s, "giga.errors")
            b.evaluate(s, f"giga.look({json.dumps(cam)}, 0)")
            t0 = time.time()
            while not b.evaluate(s, "giga.idle()") and time.time() - t0 < 120:
                time.sleep(0.5)
            assert b.evaluate(s, "giga.idle()"), "the tiles did not load in 120 s"
            prev, shot = None, None
            for _ in range(30):  # the splats are sorted off the main thread: until two frames agree
                time.sleep(1.0)
                shot = b.screenshot(s)
                if prev is not None and np.abs(shot.astype(float) - prev).mean() < 0.5 and shot.mean() > 5:
                    break
                prev = shot.astype(float)
            errors = b.console_errors() + b.evaluate(s, "giga.errors")
            fetched = [e["params"]["request"]["url"] for e in b.events if e["method"] == "Network.requestWillBeSent"]
    finally:
        srv.shutdown()
    outside = [u for u in fetched if not u.startswith((url, "data:", "blob:"))]
    assert len(fetched) > 10 and not outside, outside  # offline: nothing but this server
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "cesium.png"), shot)
    K = np.array(cam["K"]) * np.array([[W / cam["width"]], [H / cam["height"]], [1.0]])
    f, u, c = (np.array(cam[k]) for k in ("forward", "up", "center"))
    R = np.stack([np.cross(-u, f), -u, f])
    V = np.eye(4)
    V[:3, :3], V[:3, 3] = R, -R @ c
    ours = render_splats(g, V, K, W, H).image.clamp(0, 1).numpy()
    cv2.imwrite(str(out / "ours.png"), np.rint(ours[..., ::-1] * 255).astype(np.uint8))
    assert shot.shape == (H, W, 3)
    se = ((shot[..., ::-1] / 255.0 - ours) ** 2).mean(-1)
    covered = ours.max(-1) > 0.05
    assert covered.mean() > 0.2, "the view shows too little to compare"
    db = lambda x: float(10 * np.log10(1.0 / x.mean()))
    return db(se), db(se[covered]), errors


@pytest.mark.slow
@needs_node
@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium (make setup installs it)")
def test_cesium_renders_a_held_out_view_of_the_demo_as_our_renderer_does(demo_scene_dir, tmp_path):
    """The demo scene's ground truth as splats (GCP-georeferenced), exported as 3D Tiles and opened
    in CesiumJS at a held-out photo's pose, against our render of the same splats at the same size
    (the screenshots are kept in the test's folder, printed: a failure can be looked at)."""
    from core.config import load_config
    from core.demo_scene import DemoSpec, gt_splats
    from core.scene import scene_from_config
    from merger.ply import read_ply, write_ply
    from merger.tiles import export_run
    from orchestrator.stages import stage_plan
    from orchestrator.tiles_view import read_meta

    cfgp = write_config(
        tmp_path / "s.yaml", demo_scene_dir, tmp_path / "run", scene={"gcps": str(demo_scene_dir / "gcp_list.txt")}
    )
    cfg = load_config(cfgp)
    sc = scene_from_config(cfg)
    plan = stage_plan(cfg, sc, cfg.output, quiet=True)
    (cfg.output / "merged").mkdir(parents=True)
    ply = cfg.output / "merged" / "gaussians.ply"
    write_ply(ply, gt_splats(DemoSpec(), plan.georef.origin_, half=60.0, spacing=0.3))
    d = cfg.output / "export" / "3dtiles"
    assert export_run(cfg.output, cfg, sc, plan, d, cap=20_000)["tiles"] > 4  # a tree, not one tile
    held = sc.held_out(cfg.scene)
    cam = read_meta(d)["cameras"][held[len(held) // 2]]
    psnr, covered, errors = cesium_vs_ours(d, cam, read_ply(ply), 2, tmp_path)
    print(f"CesiumJS vs our render of {cam['name']}: {psnr:.1f} dB, {covered:.1f} where covered ({tmp_path})")
    assert errors == [], errors
    assert psnr >= 20.0 and covered >= 20.0, f"{psnr:.1f} / {covered:.1f} dB; see {tmp_path}"


@pytest.mark.slow
@needs_node
@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium (make setup installs it)")
def test_cesium_renders_a_trained_models_levels_and_sh_as_our_renderer_does(merged_run, tileset, tmp_path):
    """A trained model: several levels in parent and child tiles, view-dependent colour as SH of
    degree 3 turned into glTF's axes; CesiumJS with every tile against our render of the same
    Gaussians (`export_merged`, every level) at a held-out pose."""
    from core.config import load_config
    from core.scene import scene_from_config
    from merger.export import training_cameras
    from merger.merge import load_merged
    from merger.tiles import model_splats
    from orchestrator.tiles_view import read_meta
    from planner.plan import load_plan

    cfgp, run = merged_run
    cfg = load_config(cfgp)
    plan = load_plan(run)
    sc = scene_from_config(cfg, check_images=False)
    merged = load_merged(run / "merged" / "model.pt", cfg)
    g = model_splats(merged, training_cameras(sc, plan, cfg), plan, 3)
    cam = read_meta(tileset)["cameras"][sc.held_out(cfg.scene)[0]]
    psnr, covered, errors = cesium_vs_ours(tileset, cam, g, 4, tmp_path)
    print(f"CesiumJS vs our render of {cam['name']} (trained): {psnr:.1f} dB, {covered:.1f} where covered ({tmp_path})")
    assert errors == [], errors
    assert psnr >= 20.0 and covered >= 20.0, f"{psnr:.1f} / {covered:.1f} dB; see {tmp_path}"


@needs_node
def test_view_tiles_serves_the_page_tiles_and_cesium_on_localhost_only(tileset):
    import sys
    from urllib.error import HTTPError
    from urllib.request import urlopen

    from merger.tiles import walk

    p = subprocess.Popen(
        [sys.executable, "-c", "from orchestrator.cli import app; app()", "view", "RUN", "--tiles"]
        + ["--tiles-dir", str(tileset), "--port", "0"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        line = p.stdout.readline()
        assert "CesiumJS: http://127.0.0.1:" in line, line
        url = line.split("CesiumJS: ", 1)[1].split()[0]
        page = urlopen(url, timeout=10).read().decode()
        assert "/cesium/Cesium.js" in page and "giga.look" in page
        assert "http://" not in page and "https://" not in page  # nothing from outside this server
        ts = json.loads(urlopen(url + "tiles/tileset.json", timeout=10).read())
        first = next(t for t, _ in walk(ts) if "content" in t)
        r = urlopen(url + "tiles/" + first["content"]["uri"], timeout=10)
        assert r.headers["Content-Type"] == "model/gltf-binary" and r.read(4) == b"glTF"
        meta = json.loads(urlopen(url + "meta.json", timeout=10).read())
        assert len(meta["cameras"]) > 0 and meta["georeferenced"] and len(meta["blocks"]) == 2
        r = urlopen(url + "cesium/Cesium.js", timeout=10)
        assert r.headers["Content-Type"] == "text/javascript" and len(r.read()) > 1e6
        for bad in ("tiles/../../plan/plan.json", "cesium/../../../package.json", "etc/passwd"):
            with pytest.raises(HTTPError) as e:
                urlopen(url + bad, timeout=10)
            assert e.value.code == 404
    finally:
        p.terminate()
        p.wait(10)
