"""Training one block: `train_block(plan_dir, block_id, scene, cfg, out_dir)`.

Pure function of files: reads the plan and the images, writes RUN_DIR/blocks/<id>/ckpt.pt
(every `checkpoint_every` iterations and at the end) and result.json. Resumes from ckpt.pt when
present: same seed and thread count give the same parameters as an uninterrupted run.

`BlockTrainer` splits a run into small steps (set up or resume, one iteration, log, checkpoint,
evaluate), nerfstudio-style. Everything lives on one device (`worker.device`); the loop reads
nothing back to the host except at log points."""

from __future__ import annotations

import copy
import logging
import math
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from core.atomic import write_json

from . import checkpoint as ckpt
from .appearance import Appearance
from .coverage import seed_from_projection, seed_from_render
from .densify import DensifyStats, grow_and_prune
from .device import describe, image_to, mask_to, resolve_device
from .ground import default_cell, far_field, far_pixels, ground_height, near_cells
from .guard import BlockDiverged, Guard, Trip
from .losses import (
    flatten_loss,
    local_consistency_loss,
    masked_mean,
    ncc_errors,
    needle_loss,
    normal_prior_loss,
    plane_homography,
    psnr,
    relative_pose,
    reprojection_errors,
    ssim,
    weighted_geo,
)
from .model import AnchorModel
from .optim import make_optimizer, set_lr
from .render.rasterize import NonFiniteError
from .views import View, level_fn, neighbours, plan_views, render_view

log = logging.getLogger(__name__)


def drop_weights(n: int, rate: float, gen: torch.Generator) -> torch.Tensor:
    """[n] opacity factors that leave out a `rate` fraction of the Gaussians at random and scale
    the rest by 1 / (1 - rate), so that a pixel's expected opacity stays what it was (DropGaussian,
    Park et al. 2025). Few photos see each place: without it neighbouring Gaussians co-adapt
    into a texture that fits those photos only; each must then explain the pixels on its own."""
    keep = torch.rand(n, generator=gen) >= rate
    return keep.float() / (1.0 - rate)


def _gray(im: torch.Tensor) -> torch.Tensor:
    return 0.299 * im[..., 0] + 0.587 * im[..., 1] + 0.114 * im[..., 2]


def multiview_loss(model, ref: View, nbr: View, out_r, level_of, gt_r, gt_n, cfg, gen, mask_r=None, mask_n=None):
    """NCC of plane-warped 7x7 patches + forward-backward reprojection error (PGSR), sampled at
    the reference view's covered (and unmasked) pixels. Returns the weighted loss and its terms
    as tensors (no host read-back)."""
    _, out_n = render_view(model, nbr, level_of, colour=False)  # only its depth is used
    valid = (out_r.alpha[..., 0] > 0.5) & (out_r.depth[..., 0] > 0)
    if mask_r is not None:
        valid &= mask_r[..., 0] > 0
    ys, xs = torch.nonzero(valid, as_tuple=True)
    if len(ys) < 16:
        zero = out_r.image.sum() * 0
        return zero, {}
    pick = torch.randperm(len(ys), generator=gen)[: cfg.multiview_pixels].to(ys.device)
    pix = torch.stack([xs[pick], ys[pick]], -1)
    R, t = relative_pose(ref.viewmat, nbr.viewmat)
    err = reprojection_errors(out_r.depth, out_n.depth, pix, ref.K, nbr.K, R, t)
    geo_ok = err < 1.0
    w = torch.exp(-err).detach()
    geo = weighted_geo(err, geo_ok)
    N = out_r.normal[pix[:, 1], pix[:, 0]]
    nn_ = N.norm(dim=-1).clamp_min(1e-9)
    n = N / nn_[:, None]
    d = out_r.plane_dist[pix[:, 1], pix[:, 0], 0] / nn_
    Hm = plane_homography(ref.K, nbr.K, R, t, n, d.clamp_min(1e-6))
    e, inside = ncc_errors(_gray(gt_r), _gray(gt_n), pix, Hm, mask_n=mask_n)
    m = inside & geo_ok & (e < 0.9)
    ncc = torch.where(m, w * e, 0.0).sum() / m.sum().clamp_min(1)
    w_ncc, w_geo = cfg.lambda_ncc * ncc, cfg.lambda_geo * geo
    return w_ncc + w_geo, {
        "ncc": ncc.detach(),
        "geo": geo.detach(),
        "part_ncc": w_ncc.detach(),
        "part_geo": w_geo.detach(),
    }


def _rng_state(gen):
    return {"torch": torch.get_rng_state(), "gen": gen.get_state()}


class BlockTrainer:
    """One block's training run. State is the model, appearance, optimizer, densification
    statistics, the iteration and the RNGs; all of it goes into the checkpoint."""

    def __init__(
        self,
        plan_dir: Path,
        block_id: int,
        scene,
        cfg,
        out_dir: Path,
        progress: Optional[Callable[[dict], None]] = None,
        device: Optional[torch.device] = None,
    ):
        from core.config import train_hash
        from planner.plan import Plan

        self.plan_dir, self.out_dir = Path(plan_dir), Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.plan = Plan.model_validate_json((self.plan_dir / "plan.json").read_text())
        self.block_id, self.scene, self.cfg, self.tc = block_id, scene, cfg, cfg.train
        self.progress = progress
        self.block = self.plan.blocks[block_id]
        self.levels = self.plan.lv()
        self.chash, self.phash = train_hash(cfg), self.plan.config_hash
        self.device = torch.device(device) if device is not None else resolve_device(self.tc.device)
        if self.tc.threads:
            torch.set_num_threads(self.tc.threads)
        test = set(scene.held_out(cfg.scene))
        names = scene._name_to_idx()
        cam_idx = [names[n] for n in self.block.cameras]
        train_idx = [i for i in cam_idx if i not in test] or cam_idx
        # every held-out view among the block's cameras (core ones first): a block whose cell
        # holds no test view is still scored on the test views it sees
        core = [names[n] for n in self.block.core_cameras if names[n] in test]
        self.test_idx = core + [i for i in cam_idx if i in test and i not in core]
        self.n_core_test = len(core)
        # memory per block stays bounded however long it trains (issue 12)
        self.max_anchors = self.tc.max_anchors or max(1024, 4 * self.block.train_anchors)
        views = plan_views(scene, self.plan, train_idx)
        self.nbrs = neighbours(views)
        self.views = [v.to(self.device) for v in views]
        # each photo is drawn once a pass: a window renders it densify_every / photos times
        self.min_seen = self.tc.densify_every * min(0.4, self.tc.densify_min_views / max(1, len(self.views)))
        self._view_at = {v.index: v for v in self.views}
        self._has_far: dict[int, bool] = {}  # per training view: any far pixel?
        self._near: dict[int, torch.Tensor] = {}
        self._ground: Optional[float] = None
        self._planned: Optional[torch.Tensor] = None
        self.preview = (plan_views(scene, self.plan, self.test_idx[:1], self.device) or self.views[:1])[0]
        self.level_of = level_fn(self.levels)
        self.d_ref = math.sqrt(self.levels.d_min * self.levels.d_max)  # normalises the flatten loss
        self.path = self.out_dir / "ckpt.pt"
        seed = cfg.seed * 1000 + block_id
        self.gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        total = self.tc.iterations
        self.total = total
        self.d_from, self.d_until = int(self.tc.densify_from * total), int(self.tc.densify_until * total)
        self.local_from, self.mv_from = int(self.tc.local_from * total), int(self.tc.multiview_from * total)
        self.rb_from = int(self.tc.random_background_from * total)
        self.prior_until = max(1, int(self.tc.normal_prior_until * total))
        self.flat_from = int(self.tc.flatten_from * total)
        longest = max([max(v.width, v.height) for v in self.views] or [1])
        self.cover_cell = self.tc.coverage_cell or default_cell(longest)
        tc = self.tc
        self.guard = Guard(tc.guard_loss_ratio, tc.guard_psnr_drop, tc.guard_patience) if tc.guard else None
        self._good: list[tuple[int, dict]] = []
        self._psnr_log: list[float] = []
        self._setup()

    # -- state ---------------------------------------------------------------------------------
    def _new_appearance(self):
        tc = self.tc
        return Appearance(len(self.views), tc.appearance_dim).to(self.device) if tc.appearance_dim else None

    def _corrupt(self, msg: str, aside: Path):
        log.warning("block %d: %s; moved to %s", self.block_id, msg, aside.name)
        if self.progress:
            self.progress({"event": "checkpoint_corrupt", "error": msg, "moved_to": str(aside)})

    def _load_state(self, ck: dict) -> None:
        """Model, appearance, optimizer, statistics, iteration and RNGs from a checkpoint payload
        (on resume, and when a guard sends the block back to a good state)."""
        tc, dev = self.tc, self.device
        self.model = AnchorModel.from_state(ck["model"], tc.feat_dim, tc.n_offsets).to(dev)
        self.app = self._new_appearance()
        if self.app is not None:
            self.app.load_state(ck["appearance"])
        self.opt = make_optimizer(self.model, self.app)
        self.opt.load_state_dict(ck["optimizer"])  # moves the moments to the params' device
        self.stats = DensifyStats.from_state(ck["stats"]).to(dev)
        self.start = int(ck["iteration"])
        torch.set_rng_state(ck["rng"]["torch"])
        self.gen.set_state(ck["rng"]["gen"])
        self.order = ck["order"].tolist()
        self.lr_scale = float(ck.get("lr_scale", 1.0))
        self.recoveries = int(ck.get("recoveries", 0))

    def _setup(self):
        tc, dev = self.tc, self.device
        ck = ckpt.load_latest(self.out_dir, self.phash, self.chash, self.total, on_corrupt=self._corrupt)
        self.lr_scale, self.recoveries = 1.0, 0
        if ck is not None:
            self._load_state(ck)
            if self.progress:
                self.progress({"event": "resumed", "iteration": self.start, "total": self.total})
            log.info("block %d: resumed at iteration %d on %s", self.block_id, self.start, dev)
        else:
            with np.load(self.plan_dir / self.block.anchor_file) as z:
                xyz, lev = torch.from_numpy(z["xyz"]).float(), torch.from_numpy(z["level"].astype(np.int64))
                normal = torch.from_numpy(z["normal"]).float() if "normal" in z.files else torch.zeros(len(xyz), 3)
            # the planner builds every level at every SfM point; where this block's cameras
            # render no such fine level the anchor would never be rendered, trained or pruned,
            # and would only take memory and room under the cap (on Brighton most of level 1)
            renders = lev <= self.finest_level(xyz)
            xyz, lev, normal = xyz[renders], lev[renders], normal[renders]
            if tc.coverage:
                sweep = tc.coverage_sweep and len(self.views) > 1
                extra, extra_lev = seed_from_projection(
                    xyz,
                    lev,
                    self.views,
                    self.levels,
                    self.level_of,
                    self.cover_cell,
                    [self.mask(v.index) for v in self.views],
                    photo=(lambda k: _gray(self.image(self.views[k].index))) if sweep else None,
                    nbrs=self.nbrs if sweep else None,
                )
                xyz, lev = torch.cat([xyz, extra.cpu()]), torch.cat([lev, extra_lev.cpu()])
                normal = torch.cat([normal, torch.zeros(len(extra), 3)])
            voxel = torch.from_numpy(self.levels.voxel(lev.numpy())).float()
            self.model = AnchorModel(xyz, lev, voxel, tc.feat_dim, tc.n_offsets, normal).to(dev)
            self.app = self._new_appearance()
            self.opt = make_optimizer(self.model, self.app)
            self.stats = DensifyStats(self.model.num_anchors, tc.n_offsets, dev)
            self.start, self.order = 0, []
        self.resumed_from = self.start

    @property
    def background(self) -> Optional[torch.Tensor]:
        """What previews and held-out views show behind the model (`scene.background`); training
        itself composites over a random colour."""
        if not hasattr(self, "_background"):
            from core.scene import background_colour

            c = background_colour(
                self.cfg.scene.background, self.scene, [v.index for v in self.views], response=self.plan.tone()
            )
            self._background = None if c is None else torch.from_numpy(c).to(self.device)
        return self._background

    def image(self, index: int) -> torch.Tensor:
        return image_to(self.scene.image_u8(index), self.device)

    def mask(self, index: int) -> Optional[torch.Tensor]:
        """[H,W,1] 1 where the photo's pixels count, or None (no mask: all of them): the photo's
        mask, less its far field (`train.skip_far_field`, worker.ground)."""
        m = mask_to(self.scene.mask_u8(index), self.device)
        far = self.far_field(index)
        if far is None:
            return m
        keep = (~far).float()[..., None]
        return keep if m is None else m * keep

    def far_field(self, index: int) -> Optional[torch.Tensor]:
        """[H,W] bool far pixels of a training view (worker.ground.far_field: no planned anchor
        near them), or None where it has none. Nadir photos are checked once; an oblique one keeps
        its coarse cells near anchors, not its mask, so memory does not grow with the photos."""
        if not self.tc.skip_far_field or self._has_far.get(index) is False or index not in self._view_at:
            return None
        v = self._view_at[index]
        if self._ground is None:
            from planner.align import apply

            self._ground = ground_height(apply(np.asarray(self.plan.T), self.scene.points))
        if index not in self._has_far:
            self._has_far[index] = bool(far_pixels(v, self._ground).any())
            if not self._has_far[index]:
                return None
            if self._planned is None:  # the planned anchors: the same after a resume
                with np.load(self.plan_dir / self.block.anchor_file) as z:
                    self._planned = torch.from_numpy(z["xyz"]).float().to(self.device)
            self._near[index] = near_cells(self._planned, v, self.cover_cell)
        far = far_field(v, self._ground, None, self.cover_cell, near=self._near[index])
        return far if far.any() else None

    def finest_level(self, points: torch.Tensor) -> torch.Tensor:
        """[N] the finest level a training camera renders at each point: the level of its
        nearest camera (a farther one renders coarser; LOD goes by distance alone)."""
        if not hasattr(self, "_centres"):
            self._centres = torch.stack([v.center for v in self.views])
        c = self._centres.to(points)
        near = [torch.cdist(p, c).min(1).values for p in points.split(1 << 16)]
        return self.level_of(torch.cat(near) if near else points.new_zeros(0))

    # -- one iteration ---------------------------------------------------------------------------
    def step(self, it: int) -> dict:
        """One optimisation step; returns the loss terms as device tensors (read at log points)."""
        tc = self.tc
        set_lr(self.opt, it, self.total)
        if self.lr_scale != 1.0:  # lowered by each recovery from a divergence
            for g in self.opt.param_groups:
                g["lr"] *= self.lr_scale
        if not self.order:
            self.order = torch.randperm(len(self.views), generator=self.gen).tolist()
        slot = self.order.pop()
        v = self.views[slot]
        gt, m = self.image(v.index), self.mask(v.index)
        # a random background each iteration (3DGS's --random_background): a pixel left partly
        # transparent shows a different colour every time, so only opaque surfaces fit the photo
        rb = tc.random_background and it >= self.rb_from
        bg = torch.rand(3, generator=self.gen).to(self.device) if rb else None
        # Gaussian dropout ramps in linearly over the run (DropGaussian's schedule)
        rate = tc.drop_rate * it / self.total
        drop = (lambda n: drop_weights(n, rate, self.gen)) if rate > 0 else None
        dec, out = render_view(self.model, v, self.level_of, background=bg, drop=drop)
        out.means2d.retain_grad()
        loss, terms = self._photo_loss(out.image, gt, m, slot)
        loss = self._regularizers(loss, terms, it, dec, out, v, gt, m)
        loss = self._multiview(loss, terms, it, slot, out, gt, m)
        loss.backward()
        self._densify(it, dec, out, v, m, drop)
        terms["loss"] = loss.detach()
        self._last = (out.image.detach(), gt, m, len(dec.means))
        return terms

    def _photo_loss(self, img, gt, m, slot: int):
        """L1 (after the photo's appearance) + SSIM against the photo, and the appearance drift."""
        tc = self.tc
        lg = self.app.log_gain(img, slot) if self.app is not None else None
        img_a = self.app.apply(img, lg) if lg is not None else img
        l1 = masked_mean((img_a - gt).abs(), m)
        l_ssim = 1 - ssim(img, gt, m)
        w_ssim = tc.lambda_app_ssim * l_ssim
        loss = l1 + w_ssim
        terms = {"l1": l1.detach(), "ssim": l_ssim.detach(), "part_l1": l1.detach(), "part_ssim": w_ssim.detach()}
        if lg is not None and tc.lambda_appearance_drift > 0:
            # the photos' mean gain is pinned to 1: views rendered without appearance (test views,
            # the merged model, its PLY) then show the photos' average exposure in every block
            w_drift = tc.lambda_appearance_drift * self.app.drift(lg, slot)
            loss = loss + w_drift
            terms["part_drift"] = w_drift.detach()
        return loss, terms

    def _regularizers(self, loss, terms: dict, it: int, dec, out, v, gt, m):
        """`loss` plus the shape terms (flatten, needle, the SfM normal prior) and the local
        depth-normal consistency, each from its own start; their values go into `terms`."""
        tc = self.tc
        lf = flatten_loss(dec.scales) / self.d_ref
        # the decoders are shared by all anchors: flattening from the first iteration can push
        # every anchor's opacity below zero before colours fit, so it starts late and ramps in
        ramp = min(1.0, max(0.0, (it - self.flat_from) / max(1, self.flat_from)))
        w = tc.lambda_flatten * ramp * lf
        loss = loss + w
        terms.update(flatten=lf.detach(), part_flatten=w.detach())
        if tc.lambda_needle > 0:
            ln = needle_loss(dec.scales, tc.needle_ratio)
            w = tc.lambda_needle * ln
            loss = loss + w
            terms.update(needle=ln.detach(), part_needle=w.detach())
        if tc.lambda_normal_prior > 0 and it < self.prior_until:
            # the SfM surface orients the Gaussians early (walls would stay horizontal discs),
            # fading out so that the photos and the multi-view losses have the last word
            lp = normal_prior_loss(dec.quats, dec.scales, self.model.normal[dec.anchor_idx])
            w = tc.lambda_normal_prior * (1 - it / self.prior_until) * lp
            loss = loss + w
            terms.update(normal_prior=lp.detach(), part_normal_prior=w.detach())
        if it >= self.local_from and tc.lambda_local > 0:
            ll = local_consistency_loss(out.normal, out.depth, v.K, gt, out.alpha, m)
            w = tc.lambda_local * ll
            loss = loss + w
            terms.update(local=ll.detach(), part_local=w.detach())
        return loss

    def _multiview(self, loss, terms: dict, it: int, slot: int, out, gt, m):
        """`loss` plus the multi-view terms against one random neighbour, every `multiview_every`
        iterations from their start."""
        tc = self.tc
        nb = self.nbrs[slot]
        if it >= self.mv_from and (tc.lambda_ncc > 0 or tc.lambda_geo > 0) and nb and it % tc.multiview_every == 0:
            j = nb[int(torch.randint(len(nb), (1,), generator=self.gen))]
            v, nv = self.views[slot], self.views[j]
            lm, mt = multiview_loss(
                self.model, v, nv, out, self.level_of, gt, self.image(nv.index), tc, self.gen, m, self.mask(nv.index)
            )
            loss = loss + lm
            terms.update(mt)
        return loss

    def _densify(self, it: int, dec, out, v, m, drop) -> None:
        """Gradient statistics, the optimiser step, and every `densify_every` iterations inside the
        densification window: growth and pruning, then coverage seeding of the view's holes."""
        tc = self.tc
        if out.means2d.grad is not None and self.d_from <= it < self.d_until:
            # a dropped Gaussian was not seen: it must not dilute its anchor's mean gradient
            seen = out.visible & (dec.opacities > 0) if drop is not None else out.visible
            self.stats.update(dec, out.means2d.grad, seen, v.width, v.height)
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        if not (self.d_from < it < self.d_until and it % tc.densify_every == 0):
            return
        grow_and_prune(
            self.model,
            self.opt,
            self.stats,
            self.levels,
            tc.densify_every,
            tc.grad_threshold,
            tc.prune_opacity,
            max_anchors=self.max_anchors,
            finest=self.finest_level,
            min_seen=self.min_seen,
        )
        # holes left after the first half of densification get no more seeds: by then what
        # stays thin is semi-transparent canopy that growth and pruning shape, and seeding it
        # again only adds anchors (and render time)
        if not (tc.coverage and tc.coverage_renders and it < (self.d_from + self.d_until) // 2):
            return
        cell = max(4, self.cover_cell // 2)
        cap = max(64, self.model.num_anchors // 20)
        if seed_from_render(self.model, self.opt, out, v, self.levels, self.level_of, cell, mask=m, max_new=cap):
            self.stats.reset(self.model.num_anchors)

    # -- callbacks -------------------------------------------------------------------------------
    def log_progress(self, done: int, terms: dict, last_log: tuple) -> tuple:
        """The only host read-back of the loop: every `log_every` iterations."""
        now = time.perf_counter()
        if self.progress:
            img, gt, m, n_gauss = self._last
            vals = {k: float(v) for k, v in terms.items()}
            self.progress(
                {
                    "event": "progress",
                    "iteration": done,
                    "total": self.total,
                    **vals,
                    "psnr": psnr(img, gt, m),
                    "gaussians": int(n_gauss),
                    "anchors": self.model.num_anchors,
                    "it_per_s": (done - last_log[0]) / max(now - last_log[1], 1e-9),
                }
            )
        return done, now

    def _payload(self, it: int) -> dict:
        return {
            "plan_hash": self.phash,
            "config_hash": self.chash,
            "block_id": self.block_id,
            "iteration": it,
            "model": self.model.state_dict(),
            "appearance": self.app.state_dict() if self.app else {},
            "optimizer": self.opt.state_dict(),
            "stats": self.stats.state(),
            "rng": _rng_state(self.gen),
            "order": torch.tensor(self.order, dtype=torch.long),
            "levels": self.plan.levels.model_dump(),
            "alignment": self.plan.alignment,
            "lr_scale": self.lr_scale,
            "recoveries": self.recoveries,
        }

    def save_checkpoint(self, it: int, previews: bool = True):
        payload = self._payload(it)
        ckpt.save(self.path, payload)
        self._remember(it, payload)
        if self.progress:
            self.progress({"event": "checkpoint", "iteration": it, "path": str(self.path)})
        if self.progress and previews:
            with torch.no_grad():
                _, o = render_view(self.model, self.preview, self.level_of, background=self.background)
            n = o.normal / o.normal.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            self.progress(
                {
                    "event": "render",
                    "iteration": it,
                    "color": o.image.cpu().numpy(),
                    "depth": o.depth[..., 0].cpu().numpy(),
                    "normal": n.cpu().numpy(),
                }
            )

    # -- divergence guards ---------------------------------------------------------------------
    def _remember(self, it: int, payload: dict) -> None:
        """A state to come back to after a divergence: the last two taken while no guard was
        suspicious (copies: the model trains on)."""
        if self.guard is not None and self.guard.healthy and self._finite():
            self._good = (self._good + [(it, copy.deepcopy(payload))])[-2:]

    def _watch(self, done: int, terms: dict) -> Optional[int]:
        """The guards at a log point: None to go on, else the iteration training goes back to
        (a good state restored, learning rates lowered). Keeps the log's PSNR for the result."""
        img, gt, m, _ = self._last
        p = float(psnr(img, gt, m))
        self._psnr_log.append(p)
        if self.guard is None:
            return None
        trip = self.guard.check(done, float(terms["loss"]), p, self._finite())
        return None if trip is None else self._recover(trip)

    def _finite(self) -> bool:
        return all(bool(torch.isfinite(t).all()) for t in self.model.parameters())

    def _recover(self, trip: Trip) -> int:
        """Back to the newest good state from before `trip.since`, learning rates lowered; or,
        past `train.guard_max_recoveries` (or with no good state), the block fails in one line."""
        done = trip.iteration
        good = [g for g in self._good if g[0] <= trip.since]
        what = f"{trip.guard} guard at iteration {done}: {trip.detail}"
        if self.recoveries >= self.tc.guard_max_recoveries or not good:
            if self.progress:
                self.progress({"event": "guard_trip", "iteration": done, "guard": trip.guard, "detail": trip.detail})
            raise BlockDiverged(
                f"block {self.block_id} diverged ({what}) after {self.recoveries} recoveries "
                f"(train.guard_max_recoveries); lower the learning rates or the loss weights of this block"
            )
        back, state = good[-1]
        recoveries, scale = self.recoveries + 1, self.lr_scale * self.tc.guard_lr_factor
        self._good = [g for g in self._good if g[0] <= back]
        self._load_state(copy.deepcopy(state))
        self.recoveries, self.lr_scale = recoveries, scale
        self.guard.restart()
        log.warning("block %d: %s; back to iteration %d, learning rates x%g", self.block_id, what, back, scale)
        if self.progress:
            ev = {"event": "guard_trip", "iteration": done, "guard": trip.guard, "detail": trip.detail}
            self.progress({**ev, "restored_to": back, "lr_scale": scale, "recoveries": recoveries})
        return back

    # -- the run -------------------------------------------------------------------------------
    def train(self, stop_at: Optional[int] = None, should_stop: Optional[Callable[[], bool]] = None) -> dict:
        """Train to `train.iterations`. `should_stop` is polled between iterations (a signal, a
        stop request from the driver): the block checkpoints where it is and returns
        {"stopped_at": it, "interrupted": True}."""
        tc, total = self.tc, self.total
        t0 = time.perf_counter()
        last_log = (self.start, t0)
        first = it = self.start
        self._remember(it, self._payload(it))
        while it < total:
            if stop_at is not None and it >= stop_at:
                return {"stopped_at": it}
            if should_stop is not None and it > first and should_stop():
                self.save_checkpoint(it, previews=False)
                return {"stopped_at": it, "interrupted": True, "checkpoint": str(self.path)}
            done = it + 1
            if self.guard is not None and tc.random_background and it == self.rb_from > 0:
                self.guard.rebase()  # the scores step down with the random background, not a divergence
            try:
                terms = self.step(it)
            except NonFiniteError as e:  # a NaN reached the renderer within a log interval
                if self.guard is None:
                    raise
                it = self._recover(Trip(done, "non-finite", str(e), it))
                self.guard.restart()
                continue
            if done % tc.log_every == 0 or done == total:
                back = self._watch(done, terms)
                if back is not None:  # a guard tripped: on from a good state
                    it = back
                    continue
                last_log = self.log_progress(done, terms, last_log)
            if done % tc.checkpoint_every == 0 and done < total:
                self.save_checkpoint(done)
            it = done
        self.save_checkpoint(total)
        ev = evaluate_views(
            self.model,
            plan_views(self.scene, self.plan, self.test_idx, self.device),
            self.level_of,
            self.scene,
            self.background,
        )
        result = {
            "block_id": self.block_id,
            "iterations": total,
            "resumed_from": self.resumed_from,
            "train_seconds": time.perf_counter() - t0,
            "anchors": self.model.num_anchors,
            "gaussians": int(self._last[3]) if hasattr(self, "_last") else None,
            "train_cameras": len(self.views),
            "test_views": ev["views"],
            "test_psnr": ev["psnr"],
            # the median of the last five logs' training PSNR: the merge's check for a diverged block
            "train_psnr": float(np.median(self._psnr_log[-5:])) if self._psnr_log else None,
            "recoveries": self.recoveries,
            "core_test_psnr": (float(np.mean(ev["psnr_per_view"][: self.n_core_test])) if self.n_core_test else None),
            "device": describe(self.device),
            "plan_hash": self.phash,
            "config_hash": self.chash,
            "checkpoint": str(self.path),
        }
        write_json(self.out_dir / "result.json", result)
        return result


def train_block(
    plan_dir: Path,
    block_id: int,
    scene,
    cfg,
    out_dir: Path,
    progress: Optional[Callable[[dict], None]] = None,
    stop_at: Optional[int] = None,
    device: Optional[torch.device] = None,
    should_stop: Optional[Callable[[], bool]] = None,
) -> dict:
    """Train (or resume) one block. Returns the result dict also written to out_dir/result.json
    (or {"stopped_at", "interrupted"} when `should_stop` asked it to stop)."""
    return BlockTrainer(plan_dir, block_id, scene, cfg, out_dir, progress, device).train(stop_at, should_stop)


@torch.no_grad()
def evaluate_views(model, views, level_of, scene, background: Optional[torch.Tensor] = None) -> dict:
    ps = []
    for v in views:
        _, out = render_view(model, v, level_of, background=background)
        dev = out.image.device
        ps.append(psnr(out.image, image_to(scene.image_u8(v.index), dev), mask_to(scene.mask_u8(v.index), dev)))
    return {
        "views": [scene.cameras[v.index].name for v in views],
        "psnr": float(np.mean(ps)) if ps else None,
        "psnr_per_view": ps,
    }
