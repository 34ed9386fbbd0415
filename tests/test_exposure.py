"""Photo exposures from EXIF (`core.exposure`): read as the camera recorded them, relative to the
survey's median, and applied to every render of a photo's view, never to what the scene learns."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from core.exposure import EXIF_IFD, EXPOSURE_TIME, F_NUMBER, ISO, relative_exposures

BRIGHTON = Path(__file__).parent / "data" / "brighton_beach"


def _jpeg(path: Path, time=None, f=None, iso=None) -> Path:
    e = Image.Exif()
    tags = {
        EXPOSURE_TIME: None if time is None else IFDRational(*time),
        F_NUMBER: None if f is None else IFDRational(f),
        ISO: iso,
    }
    e.get_ifd(EXIF_IFD).update({k: v for k, v in tags.items() if v is not None})
    Image.fromarray(np.full((8, 8, 3), 128, np.uint8)).save(path, exif=e)
    return path


def test_exposure_is_time_times_iso_over_f_number_squared_relative_to_the_median(tmp_path, recwarn):
    p = [
        _jpeg(tmp_path / "a.jpg", (1, 100), 2.8, 100),
        _jpeg(tmp_path / "b.jpg", (1, 200), 2.8, 100),
        _jpeg(tmp_path / "c.jpg", (1, 100), 2.8, 200),
        _jpeg(tmp_path / "d.jpg", (1, 100), 5.6, 100),
        _jpeg(tmp_path / "b2.jpg", (1, 200), 2.8, 100),
    ]
    assert np.allclose(relative_exposures(p), [2, 1, 4, 0.5, 1])  # median: 1/200 s at f/2.8, ISO 100
    # a factor some photo does not record is left out for all: the times still compare
    q = p[:2] + [_jpeg(tmp_path / "e.jpg", (1, 50), 2.8, None)]
    assert np.allclose(relative_exposures(q), [1, 0.5, 2])
    assert not recwarn.list
    # a photo without an exposure time: nothing is comparable with it, none is used, and it is named
    with pytest.warns(UserWarning, match="f.jpg: no EXIF exposure time"):
        assert np.all(relative_exposures(p + [_jpeg(tmp_path / "f.jpg")]) == 1)
    # photos without EXIF (renders, PNGs): silently none
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "g.png")
    assert np.all(relative_exposures([tmp_path / "g.png", tmp_path / "missing.jpg"]) == 1)


def test_brighton_photos_are_as_bright_as_their_recorded_exposure_says():
    """The premise, on the real flight (the repository copy keeps the photos' EXIF exposures):
    the SfM points two photos share come out brighter in the one exposed longer, in proportion.
    Swapped or misread exposures would not line up."""
    import cv2

    from core.scene import load_scene

    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=2)
    g = np.array([s.gain(i) for i in range(len(s.cameras))])
    with Image.open(BRIGHTON / "images" / "DJI_0023.JPG") as a, Image.open(BRIGHTON / "images" / "DJI_0024.JPG") as b:
        t = [float(x.getexif().get_ifd(EXIF_IFD)[EXPOSURE_TIME]) for x in (a, b)]
    names = [c.name for c in s.cameras]
    assert g[names.index("DJI_0023.JPG")] / g[names.index("DJI_0024.JPG")] == pytest.approx(t[0] / t[1])
    assert g.max() / g.min() > 1.5 and np.median(g) == pytest.approx(1)
    luma = []
    for i in range(len(s.cameras)):
        img = cv2.blur(s.image(i), (5, 5)).mean(-1)
        sel = s.track_cams == i
        xy = np.clip(s.track_xy[sel].round().astype(int), 0, [s.cameras[i].width - 1, s.cameras[i].height - 1])
        luma.append(
            dict(zip(np.repeat(np.arange(len(s.points)), np.diff(s.track_offsets))[sel], img[xy[:, 1], xy[:, 0]]))
        )
    xs, ys = [], []
    for i in range(len(luma)):
        for j in range(i + 1, len(luma)):
            common = list(set(luma[i]) & set(luma[j]))
            if len(common) >= 30:
                xs.append(np.log(g[i] / g[j]))
                ys.append(np.log(np.median([luma[i][k] for k in common]) / np.median([luma[j][k] for k in common])))
    xs, ys = np.array(xs), np.array(ys)
    assert len(xs) > 50
    assert np.corrcoef(xs, ys)[0, 1] > 0.8 and 0.5 < (xs @ ys) / (xs @ xs) < 1.3


@pytest.mark.parametrize("setting", ["linear", "exif"])
def test_renders_are_at_each_photos_exposure_and_the_mesh_is_coloured_at_the_surveys(tiny_scene, tmp_path, setting):
    """The demo's photos given EXIF exposures of 1/100 s and 1/200 s: a view's render
    (background included) is the survey's render at its photo's exposure, in training
    (`render_view`) and from the merged model: times the exposure ratio (`linear`), or through
    the camera response the plan fitted (`exif`); the mesh's colour frames stay at the survey's
    exposure."""
    import shutil

    from conftest import write_config

    from core.config import load_config
    from core.scene import scene_from_config
    from merger.merge import Merged
    from merger.mesh import render_frames
    from orchestrator.stages import stage_plan
    from worker.train import train_block
    from worker.views import level_fn, load_block_model, plan_views, render_view

    d = tmp_path / "scene"
    shutil.copytree(tiny_scene, d)
    for k, p in enumerate(sorted((d / "images").iterdir())):
        with Image.open(p) as im:
            im.load()
            e = Image.Exif()
            e.get_ifd(EXIF_IFD)[EXPOSURE_TIME] = IFDRational(1, 100 * (1 + k % 2))
            im.save(p, exif=e.tobytes())
    cfg = load_config(
        write_config(tmp_path / "s.yaml", d, tmp_path / "run", train={"iterations": 5, "n_offsets": 4}),
        [f"scene.exposure={setting}"],
    )
    scene = scene_from_config(cfg)
    plan = stage_plan(cfg, scene, cfg.output, quiet=True)
    r = plan.tone()
    assert (r is None) == (setting == "linear")
    at = (
        (lambda img: 0.5 * img)
        if r is None
        else (lambda img: torch.from_numpy(r.at_exposure(img.numpy(), 0.5)).float())
    )
    v0, v1 = plan_views(scene, plan, [0, 1])
    assert (v0.gain, v1.gain) == (1.0, 0.5)  # 7 photos at 1/100 s (the median), 6 at 1/200
    train_block(cfg.output / "plan", 0, scene, cfg, cfg.output / "blocks" / "0")
    model, _ = load_block_model(cfg.output / "blocks" / "0", cfg)
    bg = torch.tensor([0.2, 0.4, 0.6])
    with torch.no_grad():
        _, dim = render_view(model, v1, level_fn(plan.lv()), background=bg)
        _, full = render_view(model, replace(v1, gain=1.0), level_fn(plan.lv()), background=bg)
        assert torch.allclose(dim.image, at(full.image), atol=1e-5) and torch.equal(dim.depth, full.depth)
        assert float(full.image.mean()) > 0.05 and not torch.allclose(dim.image, full.image, atol=0.01)
        merged = Merged([(0, model)], plan.T, plan.lv())
        merged.background = bg.numpy()
        assert torch.allclose(merged.render(v1).image, at(merged.render(replace(v1, gain=1.0)).image), atol=1e-5)
        frame = render_frames(merged, scene, plan, [1])[0]
        assert np.allclose(frame.color, merged.render(replace(v1, gain=1.0)).image.clamp(0, 1).numpy())


def test_scene_exposure_ignore_leaves_every_gain_at_one(tmp_path):
    """`ignore`, and YAML's `off` / `false` (which YAML 1.1 reads as a boolean), switch it off."""
    from conftest import write_config

    from core.config import load_config
    from core.scene import scene_from_config

    for setting, varies in (("exif", True), ("ignore", False), (False, False), (True, True)):
        cfgp = write_config(
            tmp_path / f"{setting}.yaml",
            BRIGHTON,
            tmp_path / "run",
            scene={"downscale": 2, "exposure": setting, "gt_mesh": None},
        )
        s = scene_from_config(load_config(cfgp), check_images=False)
        g = np.array([s.gain(i) for i in range(len(s.cameras))])
        assert (g.max() / g.min() > 1.5) == varies and (np.all(g == 1) != varies)
    raw = tmp_path / "raw.yaml"
    raw.write_text((tmp_path / "exif.yaml").read_text().replace("exposure: exif", "exposure: off"))
    assert "exposure: off" in raw.read_text() and load_config(raw).scene.exposure == "ignore"


def test_background_and_ground_backdrop_hold_the_photos_at_the_surveys_exposure():
    """What renders show behind the model is built from the photos divided by their exposure
    (renders multiply it back): a photo exposed twice as long gives the same backdrop, and the
    mean colour of photos at 0.5x, 1x and 2x is the scene's."""
    from test_backdrop import _Flat, _smooth_photo

    from core.scene import background_colour
    from merger.backdrop import build_backdrop
    from worker.views import aligned_views

    class Exposed(_Flat):
        def __init__(self, photo, g):
            super().__init__(np.clip(photo * g, 0, 1))
            self.g = g

        def gain(self, i):
            return self.g

    photo = _smooth_photo() * 0.45
    sky = np.array([0.1, 0.9, 0.1], np.float32)
    inner = (slice(6, -6), slice(6, -6))
    for g in (1.0, 2.0):
        s = Exposed(photo, g)
        img = build_backdrop(s, np.eye(4), [0], sky, texel_px=2.0).image(aligned_views(s, np.eye(4), [0])[0]).numpy()
        assert np.abs(img[inner] - photo[inner]).max() < 0.03
    # through a camera response: the photo exposed 1.6x as the camera shows it, taken back
    from core.exposure import fit_response

    r = fit_response(*_camera_pairs(np.random.default_rng(4), points=1500)[:3])
    s = Exposed(photo, 1.0)
    s._photo, s.g = r.at_exposure(photo, 1.6).astype(np.float32), 1.6
    for resp, tol in ((r, 0.01), (None, None)):
        img = (
            build_backdrop(s, np.eye(4), [0], sky, texel_px=2.0, response=resp)
            .image(aligned_views(s, np.eye(4), [0])[0])
            .numpy()
        )
        err = np.abs(img[inner] - photo[inner]).max()
        assert err < tol if tol else err > 0.02  # divided by 1.6 instead: 0.038 off

    class Photos:
        gains = (0.5, 1.0, 2.0)

        def image_u8(self, i):
            return np.full((4, 4, 3), round(60 * self.gains[i]), np.uint8)

        def mask_u8(self, i):
            return None

        def gain(self, i):
            return self.gains[i]

    assert np.allclose(background_colour("photos", Photos(), [0, 1, 2]), 60 / 255, atol=1e-3)
    p = Photos()
    p.image_u8 = lambda i: np.full(
        (4, 4, 3), round(255 * float(r.at_exposure(np.full(3, 0.3), p.gains[i])[0])), np.uint8
    )
    assert np.allclose(background_colour("photos", p, [0, 1, 2], response=r), 0.3, atol=3e-3)


def _camera_pairs(rng, photos=12, points=3000, noise=0.01):
    """A camera with a shoulder (f(E) = (1 - e^-2.5E) / (1 - e^-2.5)), photos at 0.7-1.5x the
    median exposure, each point seen by 4 of them: the pairs `fit_response` takes, and f, f^-1."""
    f = lambda E: (1 - np.exp(-2.5 * E)) / (1 - np.exp(-2.5))
    finv = lambda p: -np.log(1 - p * (1 - np.exp(-2.5))) / 2.5
    g = np.exp(rng.uniform(np.log(0.7), np.log(1.5), photos))
    E = finv(rng.uniform(0.05, 0.9, (points, 3)))
    a, b, d = [], [], []
    for j in range(points):
        cams = rng.choice(photos, 4, replace=False)
        for u in range(4):
            for v in range(u + 1, 4):
                i, k = cams[u], cams[v]
                a.append(f(g[i] * E[j]) * (1 + noise * rng.standard_normal(3)))
                b.append(f(g[k] * E[j]) * (1 + noise * rng.standard_normal(3)))
                d.append(np.log(g[i] / g[k]))
    return np.clip(a, 0, 1), np.clip(b, 0, 1), np.array(d), f, finv


def test_camera_response_is_recovered_from_pairs_and_maps_back_exactly():
    """From noisy pairs of a camera with a shoulder, the fitted response moves a value to another
    exposure as the camera does (within 0.01, where a straight line errs by 0.1-0.2), reports
    highlights moving less than shadows, and `to_median` undoes `at_exposure`."""
    from core.exposure import fit_response

    a, b, d, f, finv = _camera_pairs(np.random.default_rng(0))
    r = fit_response(a, b, d)
    c = np.linspace(0.1, 0.8, 15)[:, None].repeat(3, 1)
    for g in (0.7, 1.4):
        true = f(g * finv(c))
        assert np.abs(r.at_exposure(c, g) - true).max() < 0.01 < 0.09 < np.abs(c * g - true).max()
        assert np.allclose(r.to_median(r.at_exposure(c, g), g), c, atol=1e-9)
    s = r.slope.mean(0)
    assert s[2] > 0.9 and s[-3] < 0.6  # 0.1 moves with the exposure, 0.8 about half as far
    assert np.array_equal(r.at_exposure(c, 1.0), c)
    assert fit_response(a[:50], b[:50], d[:50]) is None  # too few pairs: one factor per photo


def test_render_side_response_matches_the_reference_and_has_true_gradients():
    """`worker.tone.Tone` (the renders' response, in torch) against `core.exposure.Response`
    (numpy), past both ends of the knots too, and its gradient against finite differences."""
    from core.exposure import fit_response
    from worker.tone import Tone, expose

    a, b, d, *_ = _camera_pairs(np.random.default_rng(1), points=1500)
    r = fit_response(a, b, d)
    img = np.random.default_rng(2).uniform(0.0, 1.2, (9, 7, 3))
    for g in (0.6, 1.0, 1.7):
        t = Tone(r, dtype=torch.float64).at_exposure(torch.from_numpy(img), g).numpy()
        assert np.allclose(t, r.at_exposure(img, g), rtol=1e-9, atol=1e-12)
    x = torch.from_numpy(np.random.default_rng(3).uniform(0.05, 0.95, (4, 5, 3))).requires_grad_()
    assert torch.autograd.gradcheck(lambda y: Tone(r, dtype=torch.float64).at_exposure(y, 1.3), (x,))
    assert torch.equal(expose(x, 1.3, None), x * 1.3)


def test_brighton_response_from_the_training_tracks_predicts_the_held_out_photos_better():
    """On the real flight: the response fitted on the training photos' tracks predicts how a
    held-out photo's values differ from a training photo's at the same SfM point better than one
    factor per photo (median error in log value, `core.exposure.response_errors`), and compresses the
    highlights, also from a subsample of the photos."""
    from core.exposure import response_errors, response_from_tracks, through
    from core.scene import load_scene

    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=2)
    test = s.test_indices(6)
    r = response_from_tracks(s, test)
    assert r is not None and r.pairs > 5000
    assert r.slope.mean(0)[-3] < 0.8 < r.slope.mean(0)[2]
    few = response_from_tracks(s, test, max_photos=8, window=4)  # two runs of 4 photos
    assert 1000 < few.pairs < r.pairs / 2 and few.slope.mean(0)[-3] < 0.8 < few.slope.mean(0)[2]
    e = response_errors(s, test, {"linear": lambda c, gi, gt: c * gt / gi, "curve": through(r)})
    assert len(e["linear"]) > 1500
    assert np.median(e["curve"]) < 0.8 * np.median(e["linear"])  # 0.044 against 0.080
