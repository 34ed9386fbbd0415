"""The ground backdrop (scene.background: ground): photos projected on the ground plane, gaps
filled from around, shown where nothing covers a pixel."""

import dataclasses
from pathlib import Path

import numpy as np
import torch

from core.scene import Camera


class _Flat:
    """A camera looking straight down at the plane z = 0 over a smooth photo: what the backdrop of
    that photo must give back from the same camera, and continue past its edge."""

    def __init__(self, photo: np.ndarray, f: float = 80.0, height: float = 10.0):
        H, W = photo.shape[:2]
        K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
        R = np.diag([1.0, -1.0, -1.0])  # z forward = world down, y down = world -y
        self.cameras = [Camera("a.png", K, R, -R @ np.array([0, 0, height]), W, H, Path("a.png"))]
        self.points = np.array([[x, y, 0.0] for x in (-5, 0, 5) for y in (-5, 0, 5)])
        self._photo = photo.astype(np.float32)

    def image(self, i):
        return self._photo.copy()

    def mask_u8(self, i):
        return None

    def gain(self, i):
        return 1.0


def _smooth_photo(H=60, W=80):
    yy, xx = np.mgrid[0:H, 0:W] / np.array([H, W])[:, None, None]
    return np.stack([0.2 + 0.6 * xx, 0.3 + 0.5 * yy, 0.5 + 0.3 * np.sin(3 * xx)], -1)


def test_backdrop_gives_back_a_photo_of_the_ground_and_continues_it_past_the_edge():
    from merger.backdrop import build_backdrop
    from worker.views import aligned_views

    photo = _smooth_photo()
    scene = _Flat(photo)
    sky = np.array([0.1, 0.9, 0.1], np.float32)
    bd = build_backdrop(scene, np.eye(4), [0], sky, texel_px=2.0)
    assert abs(bd.height) < 1e-9
    v = aligned_views(scene, np.eye(4), [0])[0]
    img = bd.image(v).numpy()
    inner = (slice(6, -6), slice(6, -6))  # the border's texels are half outside
    assert np.abs(img[inner] - photo[inner]).max() < 0.03
    # a camera moved past the photo's right edge: it sees the right edge's colours continued
    moved = dataclasses.replace(scene.cameras[0], t=scene.cameras[0].t - scene.cameras[0].R @ np.array([9.0, 0, 0]))
    scene.cameras.append(moved)
    out = bd.image(aligned_views(scene, np.eye(4), [1])[0]).numpy()
    right = photo[:, -3:].mean((0, 1))
    assert np.abs(out[:, -20:].mean((0, 1)) - right).max() < 0.05
    assert np.abs(out[:, -20:].mean((0, 1)) - sky).max() > 0.3
    # looking up: nothing to meet, the sky colour
    up = dataclasses.replace(v, viewmat=torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0])) @ v.viewmat)
    np.testing.assert_allclose(bd.image(up).numpy().reshape(-1, 3), np.broadcast_to(sky, (60 * 80, 3)), atol=1e-6)


def test_gaps_take_the_colour_around_them():
    from merger.backdrop import fill_gaps

    tex = np.zeros((20, 30, 3), np.float32)
    w = np.zeros((20, 30))
    tex[:, :10] = (1, 0, 0)
    tex[:, 20:] = (0, 0, 1)
    w[:, :10] = w[:, 20:] = 1
    out = fill_gaps(tex, w)
    np.testing.assert_array_equal(out[w > 0], tex[w > 0])  # known texels are kept
    assert out[:, 11, 0].min() > 0.8 and out[:, 18, 2].min() > 0.8  # near a side: that side's colour
    np.testing.assert_allclose(out[:, 14:16].sum(-1), 1.0, atol=1e-5)  # in between: a blend of the two
    assert np.isfinite(out).all()


def test_merged_model_shows_the_backdrop_and_keeps_it_on_disk(tiny_scene, tmp_path):
    """With a backdrop the merged model composites over its image exactly, and model.pt keeps it."""
    from conftest import write_config

    from core.config import load_config
    from core.scene import background_colour, scene_from_config
    from merger.backdrop import build_backdrop
    from merger.merge import Merged, load_merged, save_merged
    from orchestrator.stages import stage_plan
    from worker.model import AnchorModel
    from worker.views import plan_views

    cfg = load_config(write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run"))
    scene = scene_from_config(cfg)
    plan = stage_plan(cfg, scene, cfg.output, quiet=True)
    train = scene.training_indices(cfg.scene)
    bg = background_colour("ground", scene, train)
    bd = build_backdrop(scene, plan.T, train, bg)
    # the training photos' own views: the backdrop is nearer their photos than the mean colour is
    views = plan_views(scene, plan, train[:4])
    err_bd = np.mean([np.abs(bd.image(v).numpy() - scene.image(v.index)).mean() for v in views])
    err_mean = np.mean([np.abs(bg - scene.image(v.index)).mean() for v in views])
    assert err_bd < 0.8 * err_mean
    z = np.load(cfg.output / "plan" / plan.blocks[0].anchor_file)
    m = AnchorModel(
        torch.from_numpy(z["xyz"]).float()[:200],
        torch.from_numpy(z["level"].astype(np.int64))[:200],
        torch.full((200,), 0.05),
        cfg.train.feat_dim,
        cfg.train.n_offsets,
    )
    merged = Merged([(0, m)], plan.T, plan.lv(), bg, bd)
    v = plan_views(scene, plan, scene.held_out(cfg.scene))[0]
    over, bare = merged.render(v), merged.render(v, background=None)
    a = over.alpha.numpy()
    np.testing.assert_allclose(over.image.numpy(), bare.image.numpy() + (1 - a) * bd.image(v).numpy(), atol=1e-5)
    save_merged(tmp_path / "m.pt", merged, plan)
    back = load_merged(tmp_path / "m.pt", cfg)
    np.testing.assert_allclose(back.backdrop.texture, bd.texture)
    np.testing.assert_allclose(back.render(v).image.numpy(), over.image.numpy(), atol=1e-6)


def test_gaps_continue_the_texture_mirrored_not_smeared():
    """A forest past the photos' edge should look like a forest: the gap carries the known
    texture's grain mirrored across the edge, at the texture's own contrast, around the smooth fill."""
    from merger.backdrop import fill_gaps, mirrored_grain

    rng = np.random.default_rng(0)
    tex = np.zeros((24, 40, 3), np.float32)
    w = np.zeros((24, 40))
    tex[:, :20] = np.clip(0.5 + 0.1 * rng.standard_normal((24, 20, 3)), 0, 1)
    w[:, :20] = 1
    out = fill_gaps(tex, w)
    smooth = fill_gaps(tex, w, grain=False)
    np.testing.assert_array_equal(out[w > 0], tex[w > 0])
    g = mirrored_grain(smooth, w > 0)
    # column 19 + k takes the grain of column 19 - k (the mirror about the last known column)
    for k in (1, 3, 8):
        np.testing.assert_allclose(g[:, 19 + k], g[:, 19 - k], atol=1e-6)
    gap, seen = out[:, 21:38], tex[:, 2:19]
    grain = lambda a: float(np.abs(np.diff(a, axis=1)).mean())  # texel-to-texel change
    assert grain(gap) > 0.6 * grain(seen)  # not flat: the smooth fill alone is
    assert grain(smooth[:, 21:38]) < 0.2 * grain(seen)
    assert abs(gap.mean() - seen.mean()) < 0.02  # the grain adds texture, not a shift
    # a uniform texture has no grain to continue: the gap keeps the plain fill
    flat = np.full_like(tex, 0.4)
    np.testing.assert_allclose(fill_gaps(flat, w), 0.4, atol=1e-6)


class _Horizon:
    """Cameras 10 over the plane z = 0, pitched 20 degrees down from the horizontal (wide angle:
    the upper part of the photo is sky), at several headings; each photo ray-cast from a ground
    pattern and a sky whose colour changes with elevation and azimuth."""

    def __init__(self, headings, f: float = 40.0, W: int = 80, H: int = 60, pitch: float = 20.0):
        K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
        s, c = np.sin(np.radians(pitch)), np.cos(np.radians(pitch))
        R0 = np.array([[1.0, 0, 0], [0, -s, -c], [0, c, -s]])  # rows: right, down, forward (north)
        self.cameras = []
        for k, h in enumerate(headings):
            a = np.radians(h)
            Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
            R = R0 @ Rz.T  # turned by h about the up axis
            self.cameras.append(Camera(f"{k}.png", K, R, -R @ np.array([0, 0, 10.0]), W, H, Path(f"{k}.png")))
        self.points = np.array([[x, y, 0.0] for x in (-5, 0, 5) for y in (-5, 0, 5)])

    @staticmethod
    def sky(d: np.ndarray) -> np.ndarray:
        az = np.arctan2(d[..., 1], d[..., 0])
        el = np.arcsin(np.clip(d[..., 2] / np.linalg.norm(d, axis=-1), -1, 1))
        return np.stack([0.3 + 0.6 * np.clip(el, 0, None), 0.5 + 0.2 * np.cos(az), 0.9 + 0 * az], -1)

    def rays(self, i):
        c = self.cameras[i]
        vv, uu = np.mgrid[0 : c.height, 0 : c.width]
        d = np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu, dtype=float)], -1) @ np.linalg.inv(c.K).T
        return d @ c.R  # world directions

    def far(self, i, far: float = 100.0):
        d = self.rays(i)
        lam = -10.0 / np.where(d[..., 2] < -1e-9, d[..., 2], -1e-9)
        return (d[..., 2] >= -1e-9) | (np.hypot(lam * d[..., 0], lam * d[..., 1]) > far)

    def image(self, i):
        d = self.rays(i)
        lam = -10.0 / np.where(d[..., 2] < -1e-9, d[..., 2], -1e-9)
        x, y = self.cameras[i].center[0] + lam * d[..., 0], self.cameras[i].center[1] + lam * d[..., 1]
        ground = np.stack([0.4 + 0.1 * np.sin(x / 7), 0.5 + 0.1 * np.cos(y / 9), 0.2 + 0 * x], -1)
        return np.where(self.far(i)[..., None], self.sky(d), ground).astype(np.float32)

    def mask_u8(self, i):
        return None

    def gain(self, i):
        return 1.0


def test_sky_and_far_field_come_from_the_photos_by_direction():
    """An oblique photo shows sky: a held-out view turned 25 degrees sees the sky the photos saw
    in those directions (not one colour), and nadir photos make no sky map at all."""
    from merger.backdrop import build_backdrop, sky_lookup
    from worker.views import aligned_views

    scene = _Horizon([0.0, 50.0])  # two photos, 50 degrees apart
    mean = np.mean([scene.image(i).reshape(-1, 3).mean(0) for i in range(2)], 0).astype(np.float32)
    bd = build_backdrop(scene, np.eye(4), [0, 1], mean)
    assert bd.sky_map is not None and bd.max_range == 10.0
    held = _Horizon([25.0])
    v = aligned_views(held, np.eye(4), [0])[0]
    img, photo, far = bd.image(v).numpy(), held.image(0), held.far(0)
    assert far.mean() > 0.2
    err = np.abs(img[far] - photo[far]).mean()
    assert err < 0.03, err
    assert np.abs(mean - photo[far]).mean() > 3 * err  # one colour would be far off
    # looked up by direction (the photos face azimuth 90 and 140 degrees, 45 to either side, up to
    # 17 degrees above the horizon) it follows the sky's formula, across azimuth +-180 too
    d = torch.tensor([[np.cos(a), np.sin(a), 0.14] for a in np.radians([60.0, 100.0, 150.0, 179.0, -179.0])])
    got = sky_lookup(bd.sky_map, d).numpy()
    assert np.abs(got - _Horizon.sky(d.numpy())).max() < 0.03
    # tested at every 4th pixel (what a survey of full-size photos pays) the map is the same
    from merger.backdrop import build_sky_map

    coarse = build_sky_map(scene, np.eye(4), [0, 1], 0.0, max_side=20)
    assert np.abs(coarse - bd.sky_map).mean() < 0.02
    # the sky map travels with the model file
    from merger.backdrop import Backdrop

    back = Backdrop.from_state(bd.state())
    np.testing.assert_allclose(back.image(v).numpy(), img, atol=1e-6)
    # straight-down photos see no sky: no map, rays that miss the ground keep the one colour
    nadir = _Flat(_smooth_photo())
    assert build_backdrop(nadir, np.eye(4), [0], mean).sky_map is None
