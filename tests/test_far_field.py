"""Far field (worker.ground): oblique photos show sky and the horizon, which no anchor can explain.
Training leaves those pixels out like masked ones; the merged model shows the backdrop's sky."""

import shutil

import cv2
import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def low_oblique_scene(tmp_path_factory):
    """The tiny demo district at twice its photo size, with its oblique ring flown low (4 m): their
    upper rows are sky."""
    from conftest import TINY

    from core.demo_scene import DemoSpec, write_demo_scene

    d = tmp_path_factory.mktemp("low") / "scene"
    write_demo_scene(d, DemoSpec(**{**TINY, "width": 128, "height": 96, "focal": 100.0, "oblique_altitude": 4.0}))
    return d


def _trainer(scene_dir, run, **train):
    from conftest import write_config

    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan
    from worker.train import BlockTrainer

    cfg = load_config(
        write_config(
            run.parent / f"{run.name}.yaml",
            scene_dir,
            run,
            scene={"test_every": 0},
            partition={"cells": [1, 1]},
            train={
                "iterations": 8,
                "local_from": 0.0,
                "multiview_from": 0.0,
                "flatten_from": 0.0,
                "threads": 1,
                **train,
            },
        )
    )
    scene = scene_from_config(cfg)
    stage_plan(cfg, scene, run, quiet=True)
    return BlockTrainer(run / "plan", 0, scene, cfg, run / "blocks" / "0")


def test_far_pixels_are_the_photos_sky_and_leave_training(low_oblique_scene, tmp_path):
    """The far pixels of the low obliques are sky in their photos (the demo's flat grey: the sky
    over the district and under the horizon past its edge; the building tops that rise above the
    horizon have SfM points and stay in), the nadir photos have none, and photos that differ only
    there train bit-identical models (every loss term runs); without the setting the same photos
    give different models."""
    t = _trainer(low_oblique_scene, tmp_path / "a", skip_far_field=True)
    far = {v.index: t.far_field(v.index) for v in t.views}
    oblique = [i for i, f in far.items() if f is not None]
    assert oblique and len(oblique) < len(far)  # the obliques, not the nadir grid
    sky = []
    for i in oblique:
        f = far[i].numpy()
        assert 0.002 < f.mean() < 0.6
        photo = t.scene.image(i)
        grey = np.median(photo[f], 0)
        assert np.ptp(grey) < 0.01  # the demo's grey sky
        sky.append(np.abs(photo[f] - grey).max(-1) < 0.02)  # (its exposure varies per photo)
        m = t.mask(i)[..., 0].numpy()
        np.testing.assert_array_equal(m, (~f).astype(np.float32))
    assert np.concatenate(sky).mean() > 0.85
    # the same scene with random colours in the far pixels of every oblique, 6 pixels or more
    # inside the far field (windowed losses, SSIM's 11x11, see a pixel's neighbours)
    b = tmp_path / "b_scene"
    shutil.copytree(low_oblique_scene, b)
    rng = np.random.default_rng(0)
    altered = 0
    for i in oblique:
        cam = t.scene.cameras[i]
        p = b / "images" / cam.name
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        f = cv2.erode(far[i].numpy().astype(np.uint8), np.ones((13, 13), np.uint8), borderValue=1) > 0
        assert img.shape[:2] == f.shape
        altered += int(f.sum())
        img[f] = rng.integers(0, 256, (int(f.sum()), img.shape[2]), dtype=np.uint8)
        cv2.imwrite(str(p), img)
    assert altered > 50
    params = {}
    for skip in (True, False):
        for name, d in (("a", low_oblique_scene), ("b", b)):
            tr = _trainer(d, tmp_path / f"run_{name}_{skip}", skip_far_field=skip)
            terms = [tr.step(it) for it in range(8)]
            assert any("ncc" in x for x in terms) and any("local" in x for x in terms)
            params[name, skip] = torch.cat([p.detach().flatten() for p in tr.model.parameters()])
    assert torch.equal(params["a", True], params["b", True])
    pa, pb = params["a", False], params["b", False]
    assert pa.shape != pb.shape or not torch.allclose(pa, pb)


def test_far_pixels_of_a_camera_looking_at_the_horizon():
    """Pixels above the horizon miss the ground; just under it they meet it past 10 camera
    heights (5.7 degrees down); steeper down they are ground."""
    from worker.ground import far_pixels
    from worker.views import View

    H, W, f = 61, 41, 20.0
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    R = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # looking north, level: row 30 = horizon
    c = torch.tensor([0, 0, 10.0])
    vm = torch.eye(4)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ c
    far = far_pixels(View(0, vm, K, c, W, H), height=0.0)[:, W // 2]
    el = -torch.rad2deg(torch.atan((torch.arange(H) + 0.5 - H / 2) / f))  # each row's elevation
    assert far[el > 0].all()
    assert far[(el < 0) & (el > -5.5)].all()
    assert not far[el < -5.9].any()
