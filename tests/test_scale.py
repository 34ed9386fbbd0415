"""Scale: COLMAP binary models as flat arrays, the survey scene, bounded stages at small size."""
import json

import numpy as np
import pytest

from conftest import BRIGHTON


def test_colmap_bin_reads_and_writes_what_pycolmap_does(tmp_path):
    import pycolmap
    from core.colmap_bin import (qvec_to_rotmat, read_cameras, read_images, read_points3D, write_cameras,
                                 write_images, write_points3D)
    d = BRIGHTON / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(d))
    cams, ims, pts = read_cameras(d / "cameras.bin"), read_images(d / "images.bin"), read_points3D(d / "points3D.bin")
    assert {c.camera_id: (c.model, c.width, c.height) for c in cams.values()} == \
        {i: (c.model_name, c.width, c.height) for i, c in rec.cameras.items()}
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
        assert sorted(zip(pts.track_image[a:b].tolist(), pts.track_point2D[a:b].tolist())) == \
            sorted((e.image_id, e.point2D_idx) for e in p.track.elements)
    out = tmp_path / "m"
    out.mkdir()
    write_cameras(out / "cameras.bin", list(cams.values())); write_images(out / "images.bin", ims)
    write_points3D(out / "points3D.bin", pts)
    r2 = pycolmap.Reconstruction(str(out))                     # read back the way COLMAP does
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
    assert len({id(c.undistort) for c in s.cameras}) == 1      # one undistortion for the one camera
    again = write_survey_scene(tmp_path / "s2", spec, workers=2)   # deterministic
    assert again["n_points"] == info["n_points"] and again["n_observations"] == info["n_observations"]
    assert (tmp_path / "s" / "sparse" / "0" / "points3D.bin").read_bytes() == \
        (tmp_path / "s2" / "sparse" / "0" / "points3D.bin").read_bytes()
