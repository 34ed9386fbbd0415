"""The scene model on real data (brighton_beach, undistorted) and on the demo scene."""

import json

import numpy as np
import pytest
from conftest import BRIGHTON

from core.scene import load_scene


def reprojection_errors(scene):
    errs = []
    for ci, cam in enumerate(scene.cameras):
        sel = np.where(scene.track_cams == ci)[0]
        pidx = np.searchsorted(scene.track_offsets, sel, side="right") - 1
        uv, z = cam.project(scene.points[pidx])
        assert (z > 0).all()
        errs.append(np.linalg.norm(uv - scene.track_xy[sel], axis=1))
    return np.concatenate(errs)


@pytest.mark.parametrize("folder", ["0", "0_txt"])
def test_brighton_undistorted_reprojection(folder):
    s = load_scene(BRIGHTON / "sparse" / folder, BRIGHTON / "images")
    assert len(s.cameras) == 18 and s.cameras[0].undistort is not None
    e = reprojection_errors(s)
    assert np.median(e) < 1.0 and np.percentile(e, 95) < 2.0
    img = s.image(0)
    assert img.shape == (s.cameras[0].height, s.cameras[0].width, 3) and 0.05 < img.mean() < 0.95


def test_brighton_undistortion_straightens_image_points():
    """Undistorted observations fit a pinhole projection better than the raw ones do."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(BRIGHTON / "sparse" / "0"))
    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images")
    e_und = np.median(reprojection_errors(s))
    cam = rec.cameras[1]
    f, cx, cy = cam.params[:3]
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    raw_err = []
    for im in rec.images.values():
        R, t = im.cam_from_world().rotation.matrix(), im.cam_from_world().translation
        for p2 in im.points2D:
            if p2.has_point3D():
                X = rec.points3D[p2.point3D_id].xyz
                x = K @ (R @ X + t)
                raw_err.append(np.linalg.norm(x[:2] / x[2] - p2.xy))
    assert e_und < np.median(raw_err)


def test_downscale(tmp_path):
    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=2)
    c = s.cameras[0]
    img = s.image(0)
    assert img.shape == (c.height, c.width, 3) and c.width == 400
    e = reprojection_errors(s)
    assert np.median(e) < 0.5


def test_downscale_that_does_not_divide_rounds_and_scales_intrinsics():
    """450 / 4 = 112.5: the image is resized to 200x112 (rounded) and K follows the actual ratio."""
    full = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images")
    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=4)
    c, f = s.cameras[0], full.cameras[0]
    assert (c.width, c.height) == (200, 112)
    assert np.isclose(c.K[0, 0], f.K[0, 0] * 200 / 800) and np.isclose(c.K[1, 1], f.K[1, 1] * 112 / 450)
    assert s.image_u8(0).shape == (112, 200, 3)
    assert np.median(reprojection_errors(s)) < 0.3


def test_image_cache_is_bounded_and_holds_uint8():
    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=2, cache_mb=2)
    for i in range(len(s.cameras)):
        s.image_u8(i)
    one = s.image_u8(0)
    assert one.dtype == np.uint8 and one.nbytes == one.shape[0] * one.shape[1] * 3
    held = sum(a.nbytes for a in s.cache._d.values())
    assert s.cache.nbytes == held <= 2 * 2**20 and len(s.cache) < len(s.cameras)
    a = s.image_u8(5)
    hits = s.cache.hits
    assert s.image_u8(5) is a and s.cache.hits == hits + 1  # a hit returns the cached array
    f = s.image(5)
    assert f.dtype == np.float32 and np.allclose(f * 255, a, atol=1e-3)


def test_demo_scene_colmap_exact(demo_scene_dir):
    import pycolmap

    rec = pycolmap.Reconstruction(str(demo_scene_dir / "sparse" / "0"))
    assert rec.compute_mean_reprojection_error() < 1e-6
    assert rec.num_points3D() > 5000 and rec.compute_mean_track_length() > 3
    s = load_scene(demo_scene_dir / "sparse" / "0", demo_scene_dir / "images")
    assert reprojection_errors(s).max() < 1e-6


def test_demo_gt_mesh_matches_rendered_depth(demo_scene_dir):
    """Sparse points lie on the GT mesh, and ray-cast depth of the GT mesh equals the point depths."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(demo_scene_dir / "gt_mesh.ply"))
    s = load_scene(demo_scene_dir / "sparse" / "0", demo_scene_dir / "images")
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    d = rs.compute_distance(o3d.core.Tensor(s.points.astype(np.float32))).numpy()
    assert np.percentile(d, 99) < 1e-3
    cam = s.cameras[0]
    sel = np.where(s.track_cams == 0)[0]
    pidx = np.searchsorted(s.track_offsets, sel, side="right") - 1
    X = s.points[pidx]
    c = cam.center
    dirs = (X - c) / np.linalg.norm(X - c, axis=1, keepdims=True)
    th = rs.cast_rays(o3d.core.Tensor(np.concatenate([np.broadcast_to(c, dirs.shape), dirs], 1).astype(np.float32)))[
        "t_hit"
    ].numpy()
    assert np.abs(th - np.linalg.norm(X - c, axis=1)).max() < 1e-2


def test_demo_scene_nuisances_and_determinism(demo_scene_dir, tmp_path):
    info = json.loads((demo_scene_dir / "demo.json").read_text())
    up = np.array(info["up"])
    assert np.degrees(np.arccos(abs(up[2]))) > 5  # not a coordinate axis
    g = np.array(info["gains"])
    assert g.max() - g.min() > 0.1  # exposure differs per image
    from conftest import TINY

    from core.demo_scene import DemoSpec, write_demo_scene

    a, b = tmp_path / "a", tmp_path / "b"
    write_demo_scene(a, DemoSpec(**TINY))
    write_demo_scene(b, DemoSpec(**TINY))
    for f in sorted((a / "images").iterdir()):
        assert f.read_bytes() == (b / "images" / f.name).read_bytes()
    c = tmp_path / "c"
    write_demo_scene(c, DemoSpec(**{**TINY, "seed": 1}))
    assert (a / "images" / "img_0000.png").read_bytes() != (c / "images" / "img_0000.png").read_bytes()


@pytest.mark.parametrize("orientation", [6, 8])
def test_exif_orientation_is_ignored_as_colmap_does(tmp_path, orientation):
    """A JPEG tagged 'rotate 90' is read as stored (COLMAP's pixels), not rotated by OpenCV."""
    from PIL import Image

    from core.scene import Camera, SceneError, load_image

    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[:, :30] = (250, 20, 20)  # left half red, right half blue (as stored)
    rgb[:, 30:] = (20, 20, 250)
    p = tmp_path / "tagged.jpg"
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(rgb).save(p, quality=95, exif=exif)
    assert Image.open(p).getexif()[0x0112] == orientation
    cam = Camera("tagged.jpg", np.eye(3), np.eye(3), np.zeros(3), 60, 40, p)
    img = load_image(cam)
    assert img.shape == (40, 60, 3)
    assert img[20, 5, 0] > 200 and img[20, 55, 2] > 200
    # a camera that expects the rotated size gets a message that says what happened
    with pytest.raises(SceneError, match="EXIF"):
        load_image(Camera("tagged.jpg", np.eye(3), np.eye(3), np.zeros(3), 40, 60, p))


def test_one_undistortion_per_camera():
    """18 photos of one distorted camera share one Undistortion (and so one pair of remap maps)."""
    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=2, cache_mb=64)
    assert len(s.cameras) == 18 and len({id(c.undistort) for c in s.cameras}) == 1
    for i in range(len(s.cameras)):
        s.image_u8(i)
    assert s.cameras[0].undistort._maps is s.cameras[17].undistort._maps is not None
