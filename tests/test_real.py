"""Real photos in the loop: the per-pixel scores of `merger.photo_metrics`, and a short run of
the real-photo benchmark (`python -m bench.real`) on the real flight."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import BRIGHTON, ROOT


def test_bad_pixels_finds_holes_and_smears_where_the_photo_has_texture():
    from merger.photo_metrics import bad_pixels

    g = np.random.default_rng(0)
    photo = np.clip(0.5 + 0.2 * g.standard_normal((60, 80, 3)), 0, 1).astype(np.float32)
    photo[:, 60:] = 0.02  # a dark, flat strip (a shadow): never "bad"
    assert bad_pixels(photo, photo)["bad_frac"] == 0
    black = photo.copy()
    black[:, :20] = 0
    b = bad_pixels(black, photo)
    assert abs(b["black_frac"] - 20 / 80) < 0.02 and b["flat_frac"] < 0.02
    smear = photo.copy()
    smear[:, 20:40] = photo[:, 20:40].mean((0, 1))
    f = bad_pixels(smear, photo)
    assert 0.15 < f["flat_frac"] < 0.3 and f["black_frac"] == 0
    dark = photo.copy()
    dark[:, 60:] = 0  # black where the photo is black: fine
    assert bad_pixels(dark, photo)["bad_frac"] == 0


def test_seen_by_training_is_what_the_other_photos_frame():
    from core.scene import load_scene
    from merger.photo_metrics import seen_by_training

    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=8)
    H, W = s.cameras[17].height, s.cameras[17].width
    no_depth = np.zeros((H, W))
    assert seen_by_training(s, 17, [17], no_depth).all()  # a photo frames itself
    strip = seen_by_training(s, 17, [16], no_depth)  # its neighbour on the strip
    assert 0.3 < strip.mean() < 0.95
    far = seen_by_training(s, 17, [0], no_depth)  # the far end of the flight
    assert far.mean() < strip.mean()


def test_pixels_are_binned_by_the_training_photos_that_see_them():
    from core.scene import load_scene
    from merger.photo_metrics import by_views, pooled_by_views, seen_by_training, views_seeing

    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=8)
    H, W = s.cameras[17].height, s.cameras[17].width
    no_depth = np.zeros((H, W))
    count = views_seeing(s, 17, [16, 17], no_depth)
    assert count.min() == 1 and np.array_equal(count == 2, seen_by_training(s, 17, [16], no_depth))
    photo = np.full((H, W, 3), 0.5)
    render = photo + np.where(count == 1, 0.1, 0.01)[..., None]  # 20 dB and 40 dB
    b = by_views(render, photo, count)
    assert b["0"] == [0.0, None] and b["3"][0] == 0 and b["4+"][0] == 0
    assert abs(b["1"][0] + b["2"][0] - 1) < 1e-9 and 0 < b["2"][0] < 1
    p = pooled_by_views([b, b])
    assert p["1"]["psnr"] == 20.0 and p["2"]["psnr"] == 40.0 and p["0"]["psnr"] is None
    assert p["2"]["frac"] == round(b["2"][0], 3)
    half = by_views(photo + 0.1, photo, count)  # a worse view pools in
    assert 20 < pooled_by_views([b, half])["2"]["psnr"] < 40


def test_textured_pixels_are_the_photos_texture():
    """`textured`: the pixels whose 7x7 luma deviation passes 0.05 — a noisy half, not a flat one
    nor a smooth ramp; what splits `by_views` into the forest and the rest."""
    from merger.photo_metrics import textured

    rng = np.random.default_rng(0)
    photo = np.zeros((60, 80, 3), np.float32)
    photo[:, :40] = rng.uniform(0.2, 0.8, (60, 40, 1))  # grey noise: textured
    photo[:, 40:] = np.linspace(0.2, 0.8, 40)[None, :, None]  # a ramp: smooth
    t = textured(photo)
    assert t[:, :36].all() and not t[:, 44:].any()


def test_exposure_matching_takes_out_a_gain_and_only_a_gain():
    """A render that is the photo at 0.8 / 0.9 / 1.1 exposure: matched on the left half, the right
    half scores as the photo itself; a render with the wrong texture gains (almost) nothing."""
    from merger.photo_metrics import exposure_matched

    g = np.random.default_rng(1)
    photo = np.clip(0.4 + 0.15 * g.standard_normal((40, 60, 3)), 0.05, 0.9).astype(np.float32)
    dim = photo * np.array([0.8, 0.9, 1.1], np.float32)
    e = exposure_matched(dim, photo)
    np.testing.assert_allclose(e["gain"], [1 / 0.8, 1 / 0.9, 1 / 1.1], atol=2e-3)
    assert e["psnr_right_matched"] > 60 > e["psnr_right"]
    other = np.clip(0.4 + 0.15 * g.standard_normal((40, 60, 3)), 0.05, 0.9).astype(np.float32)
    o = exposure_matched(other, photo)
    assert abs(o["psnr_right_matched"] - o["psnr_right"]) < 1.0


def test_the_held_out_score_at_the_photos_exposure_ranks_detail_not_brightness():
    """`image_metrics`' psnr_matched (every held-out view in metrics.json): a sharp render 10-14 %
    too dark loses to a blurred one on the plain PSNR but wins at the photo's exposure; masked
    pixels (here garbage in the render) are left out of the fit and of the score."""
    import cv2
    import torch

    from merger.evaluate import image_metrics

    g = np.random.default_rng(3)
    photo = np.clip(0.45 + 0.2 * g.standard_normal((48, 64, 3)), 0.05, 0.95).astype(np.float32)
    photo = cv2.GaussianBlur(photo, (0, 0), 0.8)  # texture at a few pixels, as aerial ground has
    dim = photo * np.array([0.88, 0.86, 0.9], np.float32)
    soft = cv2.GaussianBlur(photo, (0, 0), 1.5)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    md, ms = image_metrics(t(dim), t(photo)), image_metrics(t(soft), t(photo))
    assert md["psnr"] < ms["psnr"]  # the plain score prefers the blur
    assert md["psnr_matched"] > 60 > ms["psnr_matched"] + 10  # the exposure-free one the detail
    assert abs(ms["psnr_matched"] - ms["psnr"]) < 1.0  # (a render at the photo's exposure keeps its score)
    bad = dim.copy()
    bad[:, 50:] = 1.0  # garbage in the right half, under a mask
    mask = np.ones((48, 64, 1), np.float32)
    mask[:, 50:] = 0
    mb = image_metrics(t(bad), t(photo), t(mask))
    assert mb["psnr_matched"] > 60 and image_metrics(t(bad), t(photo))["psnr_matched"] < 20


@pytest.mark.slow
def test_real_benchmark_short_run(tmp_path):
    """The benchmark end to end on the real flight at 200x112, 40 iterations: a JSON line per
    test view and a summary, the picture with one row per test view."""
    import cv2

    args = ["--iterations", "40", "--smaller", "2", "--tag", "t", "--out", str(tmp_path / "runs")]
    p = subprocess.run(
        [sys.executable, "-m", "bench.real", *args, "--results", str(tmp_path / "results")],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    lines = [json.loads(x) for x in p.stdout.splitlines() if x.startswith("{")]
    summary = lines[-1]
    views = [x for x in lines if x["case"] == "brighton_test_view"]
    assert [v["view"] for v in views] == ["DJI_0018.JPG", "DJI_0024.JPG", "DJI_0030.JPG"]  # index % 6 == 0
    for v in views:
        assert 5 < v["psnr"] < 40 and 0 <= v["black_frac"] <= 1 and 0 <= v["unseen_frac"] < 0.5
        e = v["exposure"]  # the property itself: test_exposure_matching_takes_out_a_gain_and_only_a_gain
        assert len(e["gain"]) == 3 and all(g > 0 for g in e["gain"]) and 5 < e["psnr_right"] < 60
        assert abs(sum(b["frac"] for b in v["by_views"].values()) - 1) < 0.01
        assert abs(v["by_views"]["0"]["frac"] - v["unseen_frac"]) < 0.001
        for b, whole in v["by_views"].items():  # textured and smooth pixels split each bin
            parts = [v[f"by_views_{p}"][b] for p in ("textured", "smooth")]
            assert abs(sum(x["frac"] for x in parts) - whole["frac"]) < 0.002
            if whole["psnr"] is not None and all(x["frac"] > 0.01 for x in parts):
                mse = sum(x["frac"] * 10 ** (-x["psnr"] / 10) for x in parts) / sum(x["frac"] for x in parts)
                assert abs(-10 * np.log10(mse) - whole["psnr"]) < 0.05
    assert lines[-1] == summary and summary["train_psnr"] > 5 and set(summary["train_s"]) == {"0", "1"}
    pooled = summary["test_by_views"]
    assert (
        abs(
            sum(
                summary["test_by_views_textured"][b]["frac"] + summary["test_by_views_smooth"][b]["frac"]
                for b in pooled
            )
            - 1
        )
        < 0.01
    )
    assert abs(pooled["0"]["frac"] - np.mean([v["unseen_frac"] for v in views])) < 0.002
    img = cv2.imread(summary["picture"])
    assert img.shape == (3 * 112, 4 * 200, 3)  # photo | render | marked | photos that see it
