"""Scale: COLMAP binary models as flat arrays, the survey scene, bounded stages at small size."""

import json

import numpy as np
import pytest
from conftest import BRIGHTON


def test_colmap_bin_reads_and_writes_what_pycolmap_does(tmp_path):
    import pycolmap

    from core.colmap_bin import (
        qvec_to_rotmat,
        read_cameras,
        read_images,
        read_points3D,
        write_cameras,
        write_images,
        write_points3D,
    )

    d = BRIGHTON / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(d))
    cams, ims, pts = read_cameras(d / "cameras.bin"), read_images(d / "images.bin"), read_points3D(d / "points3D.bin")
    assert {c.camera_id: (c.model, c.width, c.height) for c in cams.values()} == {
        i: (c.model_name, c.width, c.height) for i, c in rec.cameras.items()
    }
    assert len(ims) == rec.num_reg_images() and len(pts.ids) == rec.num_points3D()
    for im in ims:
        r = rec.images[im.image_id]
        assert im.name == r.name
        np.testing.assert_allclose(qvec_to_rotmat(im.qvec), r.cam_from_world().rotation.matrix(), atol=1e-9)
        np.testing.assert_allclose(im.xy, np.array([p.xy for p in r.points2D]).reshape(-1, 2))
    for k, pid in enumerate(pts.ids):
        p = rec.points3D[int(pid)]
        np.testing.assert_allclose(pts.xyz[k], p.xyz)
        a, b = pts.track_offsets[k], pts.track_offsets[k + 1]
        assert sorted(zip(pts.track_image[a:b].tolist(), pts.track_point2D[a:b].tolist())) == sorted(
            (e.image_id, e.point2D_idx) for e in p.track.elements
        )
    out = tmp_path / "m"
    out.mkdir()
    write_cameras(out / "cameras.bin", list(cams.values()))
    write_images(out / "images.bin", ims)
    write_points3D(out / "points3D.bin", pts)
    r2 = pycolmap.Reconstruction(str(out))  # read back the way COLMAP does
    assert r2.num_points3D() == rec.num_points3D() and r2.compute_num_observations() == rec.compute_num_observations()
    assert abs(r2.compute_mean_reprojection_error() - rec.compute_mean_reprojection_error()) < 1e-9


def test_survey_scene_is_a_real_distorted_survey(tmp_path):
    import cv2
    import pycolmap

    from core.scene import load_scene
    from core.survey_scene import SurveySpec, write_survey_scene

    spec = SurveySpec(cameras=12, width=400, height=300, render_width=80, seed=3)
    info = write_survey_scene(tmp_path / "s", spec, workers=1)
    rec = pycolmap.Reconstruction(str(tmp_path / "s" / "sparse" / "0"))
    assert rec.num_reg_images() == 12 and rec.num_points3D() == info["n_points"] > 1000
    cam = rec.cameras[1]
    assert cam.model_name == "OPENCV" and abs(cam.params[4]) > 0.01
    # observations are where the true lens puts the points (reprojection through pycolmap)
    err = []
    for pid in list(rec.points3D.keys())[:300]:
        p = rec.points3D[pid]
        for e in p.track.elements:
            im = rec.images[e.image_id]
            err.append(np.linalg.norm(im.project_point(p.xyz) - im.points2D[e.point2D_idx].xy))
    assert len(err) > 600 and max(err) < 1e-3
    ims = sorted(rec.images.values(), key=lambda i: i.name)
    img = cv2.imread(str(tmp_path / "s" / "images" / ims[0].name))
    assert img.shape == (300, 400, 3) and ims[0].name.endswith(".jpg")
    s = load_scene(tmp_path / "s" / "sparse" / "0", tmp_path / "s" / "images", downscale=2)
    assert len({id(c.undistort) for c in s.cameras}) == 1  # one undistortion for the one camera
    again = write_survey_scene(tmp_path / "s2", spec, workers=2)  # deterministic
    assert again["n_points"] == info["n_points"] and again["n_observations"] == info["n_observations"]
    assert (tmp_path / "s" / "sparse" / "0" / "points3D.bin").read_bytes() == (
        tmp_path / "s2" / "sparse" / "0" / "points3D.bin"
    ).read_bytes()


FUSE_MANY = r"""
import json, sys
import numpy as np
import open3d as o3d
from core.memory import peak_rss_mb, reset_peak
from merger.tsdf import Frame, fuse_stream, raycast_depth
from types import SimpleNamespace
mesh = o3d.geometry.TriangleMesh.create_box(60, 60, 0.5); mesh.translate([-30, -30, -0.5])
for k in range(9):
    b = o3d.geometry.TriangleMesh.create_box(4, 4, 3 + k); b.translate([-25 + 6 * (k % 3) * 3, -25 + 6 * (k // 3) * 3, 0]); mesh += b
rs = o3d.t.geometry.RaycastingScene(); rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
n, W, H = int(sys.argv[2]), 256, 192
K = np.array([[200.0, 0, W / 2], [0, 250.0, H / 2], [0, 0, 1]])
def frame(i):
    g = int(np.sqrt(n)); c = np.array([-24 + 48 * (i % g) / (g - 1), -24 + 48 * (i // g) / (g - 1), 25.0])
    R = np.diag([1.0, -1.0, -1.0]); vm = np.eye(4); vm[:3, :3] = R; vm[:3, 3] = -R @ c
    z, _ = raycast_depth(rs, K, vm, W, H)
    return Frame(z, np.full((H, W, 3), 0.5, np.float32), K, vm)
reset_peak()
base = peak_rss_mb()
budget = base + float(sys.argv[3])          # the budget bounds the whole process: start from what it holds
parts, st = fuse_stream(frame, n, 0.25, 1.0, budget, 80.0)
mesh = parts.weld()
print(json.dumps({"base": base, "budget": budget, "peak": peak_rss_mb(), "triangles": len(mesh.triangles), **st}))
"""


@pytest.mark.slow
def test_merge_of_many_frames_stays_within_its_budget(tmp_path):
    """196 frames (150 MB of depth and colour if held at once) fused with a budget of 100 MB over
    what the interpreter and Open3D already hold (200-260 MB, depending on the machine's wheels):
    the process's own peak RSS stays near the budget, with the same surface as one untiled grid."""
    import subprocess
    import sys

    from conftest import ROOT

    script = tmp_path / "fuse_many.py"
    script.write_text(FUSE_MANY)
    runs = {}
    for budget in (100, 4000):
        r = subprocess.run(
            [sys.executable, str(script), str(ROOT), "196", str(budget)], capture_output=True, text=True, timeout=600
        )
        assert r.returncode == 0, r.stderr[-2000:]
        runs[budget] = json.loads(r.stdout.strip().splitlines()[-1])
    small, big = runs[100], runs[4000]
    assert small["frames"] == 196 and small["tiles"] > big["tiles"] >= 1
    assert small["peak"] < small["budget"] + 60, small  # measured on the process, not a counter
    assert big["peak"] > small["peak"] + 100, big  # the frames held at once would not fit
    assert abs(small["triangles"] - big["triangles"]) < 0.02 * big["triangles"]  # same surface


def test_validate_checks_every_photo_in_parallel(tmp_path):
    import cv2
    from conftest import write_config
    from typer.testing import CliRunner

    from core.scene import SceneError, check_image, load_scene
    from core.survey_scene import SurveySpec, write_survey_scene
    from orchestrator.cli import app

    write_survey_scene(tmp_path / "s", SurveySpec(cameras=12, width=400, height=300, render_width=80), workers=1)
    s = load_scene(tmp_path / "s" / "sparse" / "0", tmp_path / "s" / "images", downscale=4)
    for c in s.cameras:
        check_image(c)
    bad = s.cameras[5].image_path
    cv2.imwrite(str(bad), np.zeros((200, 400, 3), np.uint8))  # wrong size
    with pytest.raises(SceneError, match="400x200"):
        check_image(s.cameras[5])
    cfg = write_config(tmp_path / "c.yaml", tmp_path / "s", tmp_path / "run")
    r = CliRunner().invoke(app, ["validate", str(cfg)])
    assert r.exit_code == 2 and bad.name in r.output and "400x200" in r.output
