"""Blocks that diverge: the guards trip on a runaway loss, a falling PSNR or a NaN, the block
goes back to a state from before the trouble with lower learning rates and finishes; a block
that keeps diverging fails with one line; the merge refuses a block far below its neighbours."""

import pytest
import torch

from worker.guard import Guard


def test_the_guard_trips_on_each_kind_of_trouble_and_says_since_when():
    g = Guard(ratio=10, psnr_drop=8, patience=2, window=3)
    for it, (loss, p) in enumerate([(1.0, 25), (0.5, 27), (0.4, 28), (0.45, 27.5), (0.6, 26)], start=1):
        assert g.check(it * 50, loss, p) is None and g.healthy
    assert g.check(300, 30.0, 12) is None and not g.healthy  # one spike is not a trip
    t = g.check(350, 53.0, 11)
    assert t.guard == "loss" and t.since == 300 and "0.4" in t.detail and "2 logs" in t.detail
    g.restart()
    assert g.healthy
    t = g.check(400, float("nan"), 20)
    assert t.guard == "non-finite" and "nan" in t.detail
    g = Guard(ratio=1e9, psnr_drop=8, patience=2, window=3)
    for it, p in enumerate([30, 31, 30, 29, 20, 18, 17, 16], start=1):  # PSNR falls, loss stays low
        t = g.check(it * 10, 0.1, p)
        if t:
            break
    assert t.guard == "psnr" and t.iteration == 70 and t.since == 40  # the window that first fell


def test_where_the_random_background_starts_the_guard_takes_new_minima():
    """The same fall of 12 dB and a loss 20x its minimum: a divergence before `rebase`, the new
    level after it (where the random background starts); a fall from the new level trips again."""
    steps = [(0.02, 34)] * 4 + [(0.4, 22)] * 4
    for rebase in (False, True):
        g = Guard(ratio=10, psnr_drop=8, patience=2, window=3)
        trips = []
        for it, (loss, p) in enumerate(steps, start=1):
            if rebase and it == 5:
                g.rebase()
            trips.append(g.check(it * 10, loss, p))
        assert any(trips) != rebase, trips
    for it, p in enumerate([21, 12, 11, 10, 9], start=9):
        t = g.check(it * 10, 0.4, p)
    assert t is not None and t.guard == "psnr"


def _spiky(trainer, start: int, stop: int, factor: float, once: bool = True):
    """A test hook: from iteration `start` (until `stop`) every learning rate is `factor` x what
    the schedule and the recoveries say, as a blow-up of the optimiser would make it; `once`: only
    until the first recovery (the replay runs clean)."""
    step = trainer.step

    def hooked(it):
        if not start <= it < stop or (once and trainer.recoveries):
            return step(it)
        scale = trainer.lr_scale
        trainer.lr_scale = scale * factor
        try:
            return step(it)
        finally:
            trainer.lr_scale = scale

    trainer.step = hooked


def test_a_synthetic_divergence_trips_the_guard_and_the_block_recovers(tiny_run, tmp_path):
    """The learning rates jump 30,000x for ten iterations mid-run: without the guards the block
    dies on NaN; with them it goes back to a state from before iteration 30 with halved learning
    rates and learns on from there (its PSNR over its training views rises well above that
    state's; at half the learning rate it stays below the run without the jump)."""
    from worker.render.rasterize import NonFiniteError
    from worker.train import BlockTrainer

    cfg, scene, run = tiny_run
    cfg.train.iterations, cfg.train.log_every, cfg.train.checkpoint_every = 150, 5, 20
    clean_t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / "clean")
    clean = clean_t.train()
    cfg.train.guard = False
    t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / "unguarded")
    _spiky(t, 30, 40, 3e4)
    with pytest.raises(NonFiniteError):
        t.train()
    cfg.train.guard = True
    events = []
    t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / "b", progress=events.append)
    _spiky(t, 30, 40, 3e4)
    res = t.train()
    trips = [e for e in events if e["event"] == "guard_trip"]
    assert trips and all(e["restored_to"] <= 30 for e in trips), trips
    assert res["recoveries"] == len(trips) and t.lr_scale == pytest.approx(0.5 ** len(trips))
    early = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / "early")
    early.train(stop_at=20)  # the state the recovery went back to
    ok, at_restore, base = _train_psnr(t), _train_psnr(early), _train_psnr(clean_t)
    assert clean["recoveries"] == 0 and at_restore + 2 < ok < base + 1, (at_restore, ok, base)  # it learned on
    assert all(torch.isfinite(p).all() for p in t.model.parameters())


def _train_psnr(trainer) -> float:
    """Mean PSNR over all the block's training views (the logs' PSNR is one view's)."""
    from worker.losses import psnr
    from worker.views import render_view

    with torch.no_grad():
        ps = [
            float(psnr(render_view(trainer.model, v, trainer.level_of)[1].image, trainer.image(v.index)))
            for v in trainer.views
        ]
    return sum(ps) / len(ps)


def test_a_block_that_cannot_recover_fails_with_one_line(tiny_run, tmp_path):
    from worker.guard import BlockDiverged
    from worker.train import BlockTrainer

    cfg, scene, run = tiny_run
    cfg.train.iterations, cfg.train.log_every, cfg.train.checkpoint_every = 60, 5, 20
    cfg.train.guard_max_recoveries = 1
    t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / "b")
    _spiky(t, 25, 10**9, 1e6, once=False)  # from iteration 25 on, for good
    with pytest.raises(BlockDiverged) as e:
        t.train()
    msg = str(e.value)
    assert "\n" not in msg and "block 0 diverged" in msg and "guard at iteration" in msg and "1 recoveries" in msg


def test_guards_off_leave_training_as_it_was(tiny_run, tmp_path):
    """A healthy run trains the same parameters with the guards on and off."""
    from worker.train import BlockTrainer

    cfg, scene, run = tiny_run
    out = {}
    for on in (True, False):
        cfg.train.guard = on
        t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / f"g{on}")
        t.train()
        out[on] = {k: v.clone() for k, v in t.model.state_dict().items()}
    assert out[True].keys() == out[False].keys()
    assert all(torch.equal(out[True][k], out[False][k]) for k in out[True])


def test_the_merge_refuses_a_block_far_below_its_neighbours():
    from types import SimpleNamespace

    from merger.merge import diverged_blocks

    mc = SimpleNamespace(min_block_psnr=12.0, block_psnr_margin=10.0)
    assert diverged_blocks({"0": 27.0, "1": 26.0, "2": 28.5}, mc) == {}
    bad = diverged_blocks({"0": 14.0, "1": 27.6, "2": 26.0, "3": 27.0}, mc)
    assert list(bad) == ["0"] and "below the other blocks" in bad["0"]
    bad = diverged_blocks({"0": 9.6}, mc)  # alone: the floor still holds
    assert list(bad) == ["0"] and "12" in bad["0"]
    assert diverged_blocks({"0": None, "1": 27.0}, mc) == {}  # a result from before the field


def test_every_weighted_loss_term_is_logged_and_they_add_up_to_the_loss(tiny_run, tmp_path):
    """A runaway term shows by name: the progress event carries each weighted term (`part_*`),
    they sum to the loss, and the plain progress line lists them, largest first."""
    from orchestrator.progress import plain_line
    from worker.train import BlockTrainer

    cfg, scene, run = tiny_run
    cfg.train.multiview_every = 1
    t = BlockTrainer(run / "plan", 0, scene, cfg, tmp_path / "b")
    seen = set()
    for it in range(30):  # the terms come in on their schedules
        terms = t.step(it)
        parts = {k: float(v) for k, v in terms.items() if k.startswith("part_")}
        assert sum(parts.values()) == pytest.approx(float(terms["loss"]), rel=1e-5), (it, parts, terms["loss"])
        seen |= parts.keys()
    assert {"part_l1", "part_ssim", "part_flatten", "part_local", "part_ncc", "part_geo"} <= seen
    line = plain_line(
        0, {"state": "running", "iteration": 25, "total": 30, "loss": 53.4, **parts, "part_flatten": 52.0}
    )
    assert "loss 53.4 = flatten 52" in line
