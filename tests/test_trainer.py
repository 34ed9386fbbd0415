"""Block trainer: LOD masking, growing / pruning, checkpoints and exact resume."""

import json

import numpy as np
import pytest
import torch

from planner.anchors import Levels
from worker.densify import DensifyStats, grow_and_prune
from worker.model import AnchorModel
from worker.optim import make_optimizer
from worker.views import level_fn

LV = Levels(K=3, v0=1.0, fork=2, d_min=5.0, d_max=40.0)


def model_at(xyz, level):
    xyz = torch.tensor(xyz, dtype=torch.float32)
    level = torch.tensor(level)
    return AnchorModel(xyz, level, torch.from_numpy(LV.voxel(level.numpy())).float(), feat_dim=8, n_offsets=4)


def test_level_masking_and_frustum():
    m = model_at([[0, 0, 10], [0, 0, 10.1], [0, 0, 10.2], [0, 0, -10], [100, 0, 10]], [0, 1, 2, 0, 0])
    vm = torch.eye(4)
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    f = level_fn(LV)
    assert (
        f(torch.tensor([10.0])).item() == 2
        and f(torch.tensor([20.0])).item() == 1
        and f(torch.tensor([40.0])).item() == 0
    )
    near = m.visible_anchors(torch.zeros(3), vm, K, 64, 48, f).tolist()
    assert near == [0, 1, 2]  # behind and off-screen anchors are culled
    far_vm = torch.eye(4)
    far_vm[2, 3] = 10.0  # camera 10 m further back: d ~ 20 -> level <= 1
    far = m.visible_anchors(torch.tensor([0, 0, -10.0]), far_vm, K, 64, 48, f).tolist()
    assert far == [0, 1]


def test_grow_and_prune():
    m = model_at([[0.5, 0.5, 0.5], [5.5, 0.5, 0.5], [9.5, 9.5, 0.5]], [0, 0, 0])
    with torch.no_grad():
        m.offsets[0, 2] = torch.tensor([1.0, 0, 0])  # Gaussian at x=1.5: a new voxel at level 0
    opt = make_optimizer(m, None)
    m.anchor_feat.grad = torch.ones_like(m.anchor_feat)
    m.scaling.grad = torch.ones_like(m.scaling)
    m.offsets.grad = torch.ones_like(m.offsets)
    opt.step()
    before = opt.state[m.anchor_feat]["exp_avg"].clone()
    st = DensifyStats(3, 4)
    st.denom[:] = 100
    st.anchor_denom[:] = 100
    st.grad[0, 2] = 100 * 1e-3  # mean grad 1e-3 > threshold
    st.opacity[:] = 100 * 0.5
    st.opacity[2] = 100 * 0.001  # anchor 2 nearly transparent
    info = grow_and_prune(m, opt, st, LV, every=100, grad_threshold=2e-4, prune_opacity=0.005, min_anchors=1)
    assert info["pruned"] == 1 and info["grown"] >= 1
    xyz = m.xyz.tolist()
    assert [1.5, 0.5, 0.5] in xyz and [9.5, 9.5, 0.5] not in xyz
    ea = opt.state[m.anchor_feat]["exp_avg"]
    assert ea.shape[0] == m.num_anchors == len(m.level)
    assert torch.equal(ea[:2], before[:2])  # kept anchors keep their moments
    assert (ea[2:] == 0).all()  # new anchors start from zero
    n = m.num_anchors
    st2 = DensifyStats(n, 4)
    st2.denom[:] = 100
    st2.anchor_denom[:] = 100
    st2.opacity[:] = 50
    st2.grad[0, 2] = 100 * 1e-3
    info2 = grow_and_prune(m, opt, st2, LV, every=100, grad_threshold=2e-4, prune_opacity=0.005, min_anchors=1)
    assert info2["grown"] == 0 or [1.5, 0.5, 0.5] not in m.xyz.tolist()[n:]  # no duplicate anchor


def test_a_place_few_photos_see_grows_and_prunes():
    """In a survey each place is in a few of a block's photos. An offset seen in two photos'
    renders of the window (15 of 100 iterations with 14 photos) is trusted by the photo-count
    rule: it grows, and a transparent anchor seen as often is pruned. Scaffold-GS's 40 % of the
    window would leave both alone."""
    grown = {}
    for rule in (None, 1.5 * 100 / 14):
        m = model_at([[0.5, 0.5, 0.5], [5.5, 0.5, 0.5], [9.5, 9.5, 0.5]], [0, 0, 0])
        with torch.no_grad():
            m.offsets[0, 2] = torch.tensor([1.0, 0, 0])
        opt = make_optimizer(m, None)
        st = DensifyStats(3, 4)
        st.denom[:] = 15
        st.anchor_denom[:] = 15
        st.grad[0, 2] = 15 * 1e-3
        st.opacity[:] = 15 * 0.5
        st.opacity[2] = 15 * 0.001
        info = grow_and_prune(
            m, opt, st, LV, every=100, grad_threshold=2e-4, prune_opacity=0.005, min_anchors=1, min_seen=rule
        )
        grown[rule is None] = info
        assert ([1.5, 0.5, 0.5] in m.xyz.tolist()) == (rule is not None)
    assert grown[True] == {"grown": 0, "pruned": 0, "anchors": 3}
    assert grown[False]["grown"] >= 1 and grown[False]["pruned"] == 1


def test_the_trust_rule_counts_the_blocks_photos(tiny_run, tmp_path):
    from worker.train import BlockTrainer

    cfg, scene, run = tiny_run
    cfg.train.coverage = False
    t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / "b")
    n = len(t.views)
    assert t.min_seen == pytest.approx(min(0.4, 1.5 / n) * cfg.train.densify_every)


def test_resume_matches_uninterrupted_run(tiny_run, tmp_path):
    from worker.checkpoint import load
    from worker.train import train_block

    cfg, scene, run = tiny_run
    torch.set_num_threads(1)
    a = tmp_path / "a"
    b = tmp_path / "b"
    events = []
    ra = train_block(run / "plan", 0, scene, cfg, a, progress=events.append)
    assert {"checkpoint", "progress", "render"} <= {e["event"] for e in events}
    part = train_block(run / "plan", 0, scene, cfg, b, stop_at=15)
    assert part == {"stopped_at": 15}
    assert load(b / "ckpt.pt")["iteration"] == 15
    rb = train_block(run / "plan", 0, scene, cfg, b)
    assert rb["resumed_from"] == 15 and ra["resumed_from"] == 0
    ca, cb = load(a / "ckpt.pt"), load(b / "ckpt.pt")
    assert ca["iteration"] == cb["iteration"] == 30
    for k, v in ca["model"].items():
        assert torch.equal(v, cb["model"][k]), k
    assert ra["test_psnr"] == rb["test_psnr"]
    assert json.loads((b / "result.json").read_text())["iterations"] == 30


def test_checkpoint_from_other_config_is_refused(tiny_run, tmp_path):
    from worker.checkpoint import CheckpointError
    from worker.train import train_block

    cfg, scene, run = tiny_run
    out = tmp_path / "c"
    train_block(run / "plan", 0, scene, cfg, out, stop_at=15)
    ck = torch.load(out / "ckpt.pt", weights_only=True)  # safe loading works
    assert ck["format"].startswith("giga-block-ckpt")
    cfg2 = cfg.model_copy(deep=True)
    cfg2.train.lambda_ncc = 0.5
    with pytest.raises(CheckpointError, match="another train config"):
        train_block(run / "plan", 0, scene, cfg2, out)
    cfg3 = cfg.model_copy(deep=True)
    cfg3.train.iterations = 5  # fewer iterations than already trained
    with pytest.raises(CheckpointError, match="more than train.iterations"):
        train_block(run / "plan", 0, scene, cfg3, out)


def test_corrupt_latest_checkpoint_resumes_from_previous(tiny_run, tmp_path):
    from worker.checkpoint import load
    from worker.train import train_block

    cfg, scene, run = tiny_run
    out = tmp_path / "c"
    cfg.train.checkpoint_every = 10  # not part of the identity
    train_block(run / "plan", 0, scene, cfg, out, stop_at=25)  # checkpoints at 10 and 20
    assert load(out / "ckpt.pt")["iteration"] == 20 and load(out / "ckpt.prev.pt")["iteration"] == 10
    assert json.loads((out / "ckpt.json").read_text())["iteration"] == 20
    data = (out / "ckpt.pt").read_bytes()
    (out / "ckpt.pt").write_bytes(data[: len(data) // 2])  # a write cut short
    events = []
    r = train_block(run / "plan", 0, scene, cfg, out, progress=events.append, stop_at=12)
    assert r == {"stopped_at": 12}
    kinds = {e["event"]: e for e in events}
    assert "checkpoint_corrupt" in kinds and "unreadable" in kinds["checkpoint_corrupt"]["error"]
    assert kinds["resumed"]["iteration"] == 10  # from the previous checkpoint
    aside = list(out.glob("ckpt.pt.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == data[: len(data) // 2]  # kept for inspection


def test_raising_iterations_continues_and_stop_request_checkpoints(tiny_run, tmp_path):
    from worker.checkpoint import load
    from worker.train import train_block

    cfg, scene, run = tiny_run
    out = tmp_path / "c"
    r1 = train_block(run / "plan", 0, scene, cfg, out)
    n = cfg.train.iterations
    cfg2 = cfg.model_copy(deep=True)
    cfg2.train.iterations = n + 20
    polls = []

    def stop():  # a stop request arrives after 7 more iterations
        polls.append(1)
        return len(polls) > 7

    r2 = train_block(run / "plan", 0, scene, cfg2, out, should_stop=stop)
    assert r2["interrupted"] and n < r2["stopped_at"] < n + 20
    assert load(out / "ckpt.pt")["iteration"] == r2["stopped_at"]  # checkpointed where it stopped
    r3 = train_block(run / "plan", 0, scene, cfg2, out)
    assert r3["resumed_from"] == r2["stopped_at"] and r3["iterations"] == n + 20
    assert r1["config_hash"] == r3["config_hash"]  # iterations are not part of the train identity
    assert not list(out.glob(".*.tmp"))


def test_densify_grows_on_the_planner_lattice_without_duplicates():
    """Anchors built by the planner from a point cloud whose minimum is off the 0-anchored grid;
    every offset of every anchor pushed to a large gradient: growth at the same level must find
    the planner's own voxels occupied (no near-duplicates), and every anchor, grown or planned,
    sits in one voxel of its level's lattice."""
    from planner.anchors import build_anchors, derive_levels

    rng = np.random.default_rng(3)
    pts = rng.uniform([3.37, -7.71, 0.13], [23.37, 12.29, 4.13], (4000, 3))
    lv = derive_levels(pts, np.full(len(pts), 20.0), K=3, v0=2.0)
    assert lv.origin == tuple(pts.min(0))
    xyz, level = build_anchors(pts, lv)
    m = AnchorModel(
        torch.tensor(xyz, dtype=torch.float32),
        torch.tensor(level),
        torch.from_numpy(lv.voxel(level)).float(),
        feat_dim=8,
        n_offsets=4,
    )
    with torch.no_grad():  # offsets within a quarter voxel of their anchor
        m.offsets.copy_(torch.from_numpy(rng.uniform(-0.25, 0.25, m.offsets.shape)).float())
        m.scaling[:, :3] = torch.log(torch.from_numpy(lv.voxel(level)).float())[:, None]
    opt = make_optimizer(m, None)
    A = m.num_anchors
    st = DensifyStats(A, 4)
    st.denom[:] = 100
    st.anchor_denom[:] = 100
    st.opacity[:] = 50
    st.grad[:] = 100 * 1.0  # every offset far above threshold
    info = grow_and_prune(m, opt, st, lv, every=100, grad_threshold=2e-4, prune_opacity=0.005, min_anchors=1)
    assert info["grown"] > 0  # the next level's voxels grow
    new_level = m.level[A:]
    assert (new_level >= 1).all()  # nothing new at the parents' own level
    planned = torch.arange(m.num_anchors) < A
    for l in range(lv.K):
        k = lv.keys(m.xyz[m.level == l].double(), l)
        assert len(torch.unique(k, dim=0)) == len(k), f"duplicate anchors at level {l}"
        # planned anchors at their points' centroid, inside their voxel; grown ones at its centre
        off = m.xyz[m.level == l].double() - lv.centres(k, l).double()
        mine = planned[m.level == l]
        assert (off[mine].abs() <= 0.5 * lv.voxel(l) + 1e-4).all(), f"a planned anchor outside its voxel at level {l}"
        assert torch.allclose(off[~mine], torch.zeros_like(off[~mine]), atol=1e-4), f"off-lattice growth at level {l}"


def test_no_anchor_grows_at_a_level_no_camera_renders():
    """Growth one level finer than the parent is only kept where some training camera is near
    enough to render that level: elsewhere the anchor would never be rendered, trained or pruned."""
    f = level_fn(LV)  # 10 m -> level 2, 20 m -> 1, 40 m -> 0
    cam = torch.tensor([[0.0, 0.0, 20.5]])  # one camera, 20 m above x = 0

    def finest(p):
        return f(torch.cdist(p, cam).min(1).values)

    def grown_levels(finest_fn):
        xs = [[0.5 + 6 * i, 0.5, 0.5] for i in range(6)]  # x = 0.5 .. 30.5
        m = model_at(xs, [0] * 6)
        with torch.no_grad():
            m.offsets[:] = torch.tensor([0.3, 0.3, 0.0])
        st = DensifyStats(6, 4)
        st.denom[:] = 100
        st.anchor_denom[:] = 100
        st.opacity[:] = 50
        st.grad[:] = 100 * 1.0
        grow_and_prune(
            m,
            make_optimizer(m, None),
            st,
            LV,
            every=100,
            grad_threshold=2e-4,
            prune_opacity=0.005,
            min_anchors=1,
            finest=finest_fn,
        )
        return m.xyz[6:], m.level[6:]

    xyz, lev = grown_levels(None)
    assert (lev > finest(xyz)).any()  # without the rule: level 1 where no camera renders it
    xyz, lev = grown_levels(finest)
    assert len(lev) > 0 and (lev == 1).any()  # near the camera level 1 still grows
    assert (lev <= finest(xyz)).all()  # and nowhere else


def test_planner_and_training_use_one_level_rule():
    lv = Levels(K=5, v0=4.0, fork=2, d_min=5.0, d_max=160.0)
    d = np.geomspace(1.0, 400.0, 2001)
    assert np.array_equal(lv.level_for(d), level_fn(lv)(torch.from_numpy(d)).numpy())


def test_growth_stops_at_the_anchor_cap_keeping_the_largest_gradients():
    m = model_at([[0.5, 0.5, 0.5], [5.5, 0.5, 0.5], [9.5, 9.5, 0.5]], [0, 0, 0])
    with torch.no_grad():  # each anchor's offsets reach 4 new level-0 voxels along x
        for k in range(4):
            m.offsets[:, k] = torch.tensor([k + 1.0, 0, 0])
    opt = make_optimizer(m, None)
    one = Levels(K=1, v0=1.0, fork=2, d_min=5.0, d_max=40.0)  # level 0 only: no finer candidates

    def stats(scale):
        st = DensifyStats(m.num_anchors, 4)
        st.denom[:] = 100
        st.anchor_denom[:] = 100
        st.opacity[:] = 50
        st.grad[:] = 100 * 1e-3 * scale
        return st

    g = torch.zeros(3, 4)
    g[1] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    g[0] = 0.5
    g[2] = 0.6
    info = grow_and_prune(
        m, opt, stats(g), one, every=100, grad_threshold=2e-4, prune_opacity=0.005, min_anchors=1, max_anchors=5
    )
    assert info["grown"] == 2 and m.num_anchors == 5
    new = sorted(tuple(x) for x in m.xyz[3:].tolist())
    assert new == [(8.5, 0.5, 0.5), (9.5, 0.5, 0.5)]  # anchor 1's two largest gradients
    info = grow_and_prune(
        m,
        opt,
        stats(torch.ones(5, 4)),
        one,
        every=100,
        grad_threshold=2e-4,
        prune_opacity=0.005,
        min_anchors=1,
        max_anchors=5,
    )
    assert info["grown"] == 0 and m.num_anchors == 5  # full: nothing grows


def test_appearance_starts_as_identity_and_keeps_a_bounded_positive_gain():
    """The appearance net multiplies the render by a per-pixel gain. Unbounded (1 + net) and
    trained at lr 0.05, it went negative on a poorly covered block, which turned every colour
    gradient around: the block's opacities died (test PSNR 10.5 dB). The gain is now
    exp(log 2 * tanh(net / log 2)): 1 at the start, always in [1/2, 2]."""
    from worker.appearance import Appearance

    torch.manual_seed(0)
    app = Appearance(3, dim=4, down=4)
    img = torch.rand(16, 24, 3)
    assert torch.allclose(app(img, 1), img, atol=1e-6)
    with torch.no_grad():
        for p in app.parameters():
            p.normal_(0, 30.0)  # far beyond anything training reaches
    gain = app(img, 2) / img.clamp_min(1e-6)
    ok = img > 1e-3
    assert gain[ok].min() >= 0.5 - 1e-4 and gain[ok].max() <= 2.0 + 1e-4
    assert (gain[ok] < 0.9).any() and (gain[ok] > 1.1).any()  # and it does move
    # d(I_a)/d(I) keeps the sign of the identity: the scene's colour gradients are never reversed
    img.requires_grad_(True)
    app(img, 2).sum().backward()
    assert (img.grad > 0).float().mean() > 0.99


def test_appearance_drift_pins_the_photos_mean_gain_to_one():
    """Colours and gains are defined up to a common factor. Photos of one scene dimmed to 0.8,
    0.85 and 0.9 are fitted by the scene's colours and the appearance gains together; unpinned,
    the gains take part of the dimming and the scene's colours stay too bright (a render without
    appearance, as test views and the PLY are, is off by that much), pinned the gains average 1
    and the colours move to the photos' mean, fitting the photos as well as before."""
    from torch import nn

    from worker.appearance import Appearance

    torch.manual_seed(0)
    base = torch.rand(16, 16, 3) * 0.5 + 0.25
    photos = [base * g for g in (0.8, 0.85, 0.9)]

    def fit(weight: float):
        torch.manual_seed(1)
        app = Appearance(3, dim=4, down=4)
        colour = nn.Parameter(base.clone())  # the scene, started at the undimmed colours
        opt = torch.optim.Adam([{"params": app.parameters(), "lr": 0.03}, {"params": [colour], "lr": 0.01}])
        for it in range(600):
            i = it % 3
            lg = app.log_gain(colour, i)
            loss = (app.apply(colour, lg) - photos[i]).abs().mean()
            if weight:
                loss = loss + weight * app.drift(lg, i)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            err = sum(float((app(colour, i) - photos[i]).abs().mean()) for i in range(3))
            gain = float(torch.exp(torch.stack([app.log_gain(colour, i).mean() for i in range(3)]).mean()))
            return err, gain, float((colour / base).mean())

    err_free, g_free, c_free = fit(0.0)
    err_pinned, g_pinned, c_pinned = fit(1.0)
    assert g_free < 0.95 and c_free > 0.9  # the gains took the dimming
    assert abs(g_pinned - 1) < 0.01 and abs(c_pinned - 0.85) < 0.01
    assert err_pinned < err_free + 0.002  # and the photos fit as well


def test_the_drift_pin_holds_on_a_block_of_many_photos():
    """The cause of the blocks that diverged: the pin took the mean of every photo's gain as
    last seen (up to a block's photo count of steps old) and kept correcting what it had
    already corrected. 72 photos (exposures +-15 %), the scene started at half its brightness,
    the trainer's learning rates: with stale gains (the old pin, `Stale`) the drift term swings
    up to its bound (1.44 x 72) and the mean gain ends at a bound with the colours twice too
    bright; with today's gains of this photo and 8 others, the mean gain stays at 1 and the
    colours at the photos' mean."""
    from torch import nn

    from worker.appearance import Appearance

    class Stale(Appearance):
        def __init__(self, n, **kw):
            super().__init__(n, **kw)
            self.register_buffer("mean_log_gain", torch.zeros(n, 3))  # each photo's gain as last seen

        def drift(self, log_gain, index):
            g = log_gain.mean((0, 2, 3))
            n = len(self.mean_log_gain)
            mean = (self.mean_log_gain.sum(0) - self.mean_log_gain[index] + g) / n
            with torch.no_grad():
                self.mean_log_gain[index] = g.detach()
            return n * (mean**2).sum()

    def fit(cls):
        torch.manual_seed(0)
        n = 72
        base = torch.rand(32, 32, 3) * 0.5 + 0.25
        photos = [base * e for e in torch.exp(torch.randn(n) * 0.15)]
        app = cls(n, dim=32)
        colour = nn.Parameter(base * 0.5)
        opt = torch.optim.Adam([{"params": app.parameters(), "lr": 0.002}, {"params": [colour], "lr": 0.01}], eps=1e-15)
        order, worst = [], 0.0
        gen = torch.Generator().manual_seed(0)
        for it in range(1500):
            order = order or torch.randperm(n, generator=gen).tolist()
            i = order.pop()
            lg = app.log_gain(colour, i)
            d = app.drift(lg, i)
            loss = (app.apply(colour, lg) - photos[i]).abs().mean() + d
            opt.zero_grad()
            loss.backward()
            opt.step()
            worst = max(worst, float(d.detach())) if it >= 300 else worst
        with torch.no_grad():
            mean = float(torch.stack([app.log_gain(colour, j).mean() for j in range(n)]).mean())
        return worst, mean, float((colour / base).mean().detach())

    worst, mean, bright = fit(Stale)
    assert worst > 50 and abs(mean) > 0.5 and bright > 1.5  # it ran away
    worst, mean, bright = fit(Appearance)
    assert worst < 0.5 and abs(mean) < 0.02 and abs(bright - 1) < 0.06, (worst, mean, bright)


def test_an_appearance_state_from_before_the_render_cache_loads():
    """A checkpoint of the old pin (its `mean_log_gain`, no render cache) resumes with the same
    net and embeddings and nothing cached."""
    from worker.appearance import Appearance

    torch.manual_seed(0)
    old = Appearance(4, dim=4)
    st = {k: v for k, v in old.state_dict().items() if k not in ("small", "cached", "turn")}
    st["mean_log_gain"] = torch.zeros(4, 3)
    new = Appearance(4, dim=4)
    new.load_state(st)
    assert not new.cached.any()
    assert all(torch.equal(a, b) for a, b in zip(old.parameters(), new.parameters()))


def test_a_geometry_only_render_matches_the_full_one_and_its_gradients():
    """The multi-view loss uses only the neighbour's depth, rendered without colour channels:
    alpha, normal, plane distance and depth, and the gradient a depth loss sends to every
    model parameter, are the same to the bit."""
    from test_coverage import nadir_view

    from worker.views import render_view

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(200, 3, generator=g) * torch.tensor([8.0, 6.0, 1.0]) - torch.tensor([4.0, 3.0, 0.0])
    m = model_at(xyz.tolist(), [0] * 200)
    v = nadir_view(80, 60, f=50.0, height_m=10.0)
    lv = level_fn(LV)
    res = []
    for colour in (True, False):
        m.zero_grad(set_to_none=True)
        _, out = render_view(m, v, lv, colour=colour)
        (out.depth.square().mean() + out.normal.sum() * 0.1).backward()
        res.append((out, {k: p.grad.clone() for k, p in m.named_parameters() if p.grad is not None}))
    (full, gf), (geo, gg) = res
    assert full.image.shape[-1] == 3 and geo.image.shape[-1] == 0
    assert full.alpha.mean() > 0.05 and full.alpha.max() > 0.5  # something rendered
    for k in ("alpha", "normal", "plane_dist", "depth"):
        assert torch.equal(getattr(full, k), getattr(geo, k)), k
    assert gf.keys() == gg.keys() and len(gf) >= 4
    for k in gf:
        assert torch.equal(gf[k], gg[k]), k


def test_block_starts_without_planned_anchors_its_cameras_never_render(tiny_run, tmp_path):
    """The planner builds every level at every SfM point; a block keeps those its own cameras
    render somewhere (the nearest camera's level rule) and drops the rest before training."""
    from worker.train import BlockTrainer

    cfg, scene, run = tiny_run
    cfg.train.coverage = False
    t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / "b")
    with np.load(run / "plan" / t.block.anchor_file) as z:
        xyz, lev = torch.from_numpy(z["xyz"]).float(), torch.from_numpy(z["level"].astype(np.int64))
    idle = lev > t.finest_level(xyz)
    assert idle.any() and (~idle).any()  # the plan has both kinds
    assert t.model.num_anchors == int((~idle).sum())
    assert (t.model.level <= t.finest_level(t.model.xyz)).all()
    rendered = torch.zeros(len(xyz), dtype=torch.bool)  # nothing dropped was ever rendered
    for v in t.views:
        rendered[torch.nonzero((lev <= t.level_of((xyz - v.center).norm(dim=-1))))[:, 0]] = True
    assert not (rendered & idle).any()


def test_gaussian_dropout_keeps_the_expected_opacity_and_counts_only_rendered_gaussians(tiny_run, tmp_path):
    """Dropout leaves out a `rate` share of the Gaussians and scales the rest so that the
    expected opacity is unchanged; a dropped Gaussian was not seen, so it must not lower its
    anchor's mean gradient (densification would grow less)."""
    from worker.train import BlockTrainer, drop_weights

    w = drop_weights(200_000, 0.3, torch.Generator().manual_seed(0))
    assert abs(float((w == 0).float().mean()) - 0.3) < 0.01 and abs(float(w.mean()) - 1) < 0.01
    assert torch.allclose(w.unique(), torch.tensor([0.0, 1 / 0.7]))
    cfg, scene, run = tiny_run
    cfg.train.coverage = False
    seen = {}
    for rate in (0.0, 0.9):
        cfg.train.drop_rate = rate
        t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / f"b{rate}")
        it = 21  # inside densification, no growth step; rate 0.63
        t.step(it)
        seen[rate] = float(t.stats.denom.sum())
    assert seen[0.0] > 100
    assert abs(seen[0.9] / seen[0.0] - (1 - 0.9 * 21 / 30)) < 0.05


def test_the_random_background_starts_where_it_is_told(tiny_run, tmp_path, monkeypatch):
    """`train.random_background_from`: the training renders have no background before that
    fraction of the iterations and a fresh random colour at every one after it."""
    import worker.train as wt

    cfg, scene, run = tiny_run
    c = cfg.model_copy(deep=True)
    c.train.coverage = False
    c.train.iterations = 10
    c.train.random_background, c.train.random_background_from = True, 0.6
    seen = []
    real = wt.render_view

    def spy(*a, **kw):
        seen.append(kw.get("background"))
        return real(*a, **kw)

    monkeypatch.setattr(wt, "render_view", spy)
    t = wt.BlockTrainer(run / "plan", 0, scene, c, tmp_path / "b")
    for it in range(10):
        n = len(seen)
        t.step(it)
        seen[n + 1 :] = []  # the training render is the step's first (the multi-view terms render more)
    assert all(b is None for b in seen[:6]) and all(b is not None for b in seen[6:]) and len(seen) == 10
    assert len({tuple(b.tolist()) for b in seen[6:]}) == 4  # a new colour each iteration
