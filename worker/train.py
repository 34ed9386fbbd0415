"""Training one block: `train_block(plan_dir, block_id, scene, cfg, out_dir)`.

Pure function of files: reads the plan and the images, writes RUN_DIR/blocks/<id>/ckpt.pt
(every `checkpoint_every` iterations and at the end) and result.json. Resumes from ckpt.pt when
present: same seed and thread count give the same parameters as an uninterrupted run."""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
import torch.nn.functional as F

from core.atomic import write_json

from . import checkpoint as ckpt
from .appearance import Appearance
from .densify import DensifyStats, grow_and_prune
from .losses import (flatten_loss, local_consistency_loss, ncc_errors, plane_homography, psnr,
                     relative_pose, reprojection_errors, ssim)
from .model import AnchorModel
from .optim import make_optimizer, set_lr
from .render import rasterize

log = logging.getLogger(__name__)


@dataclass
class View:
    index: int            # scene camera index
    viewmat: torch.Tensor
    K: torch.Tensor
    center: torch.Tensor
    width: int
    height: int


def aligned_views(scene, T: np.ndarray, indices) -> list[View]:
    Ti = np.linalg.inv(T)
    out = []
    for i in indices:
        c = scene.cameras[i]
        vm = c.viewmat @ Ti
        out.append(View(i, torch.tensor(vm, dtype=torch.float32), torch.tensor(c.K, dtype=torch.float32),
                        torch.tensor((T @ np.append(c.center, 1))[:3], dtype=torch.float32), c.width, c.height))
    return out


def neighbours(views: list[View], max_angle: float = 30.0, k: int = 8) -> list[list[int]]:
    """PGSR's neighbour choice: viewing directions within `max_angle`, centres not coincident, nearest k."""
    fw = torch.stack([v.viewmat[2, :3] for v in views])
    cc = torch.stack([v.center for v in views])
    d = torch.cdist(cc, cc)
    med = d[d > 0].median() if (d > 0).any() else torch.tensor(1.0)
    cosang = fw @ fw.T
    out = []
    for i in range(len(views)):
        ok = (cosang[i] > math.cos(math.radians(max_angle))) & (d[i] > 0.01 * med) & (d[i] < 3 * med)
        ok[i] = False
        cand = torch.nonzero(ok)[:, 0]
        out.append(cand[d[i, cand].argsort()[:k]].tolist())
    return out


def level_fn(levels):
    def f(d: torch.Tensor) -> torch.Tensor:
        x = torch.round(torch.log2(levels.d_max / d.clamp_min(1e-9)) / math.log2(levels.fork))
        return x.clamp(0, levels.K - 1).long()
    return f


def render_view(model, v: View, level_of, appearance=None, slot=None, **kw):
    idx = model.visible_anchors(v.center, v.viewmat, v.K, v.width, v.height, level_of)
    dec = model.decode(idx, v.center)
    out = rasterize(dec.means, dec.quats, dec.scales, dec.opacities, dec.colors, v.viewmat, v.K,
                    v.width, v.height, **kw)
    return dec, out


def multiview_loss(model, ref: View, nbr: View, out_r, level_of, gt_r, gt_n, cfg, gen):
    """NCC of plane-warped 7x7 patches + forward-backward reprojection error (PGSR)."""
    _, out_n = render_view(model, nbr, level_of)
    H, W = ref.height, ref.width
    valid = (out_r.alpha[..., 0] > 0.5) & (out_r.depth[..., 0] > 0)
    ys, xs = torch.nonzero(valid, as_tuple=True)
    if len(ys) < 16:
        return out_r.image.sum() * 0, {}
    pick = torch.randperm(len(ys), generator=gen)[:2048]
    pix = torch.stack([xs[pick], ys[pick]], -1)
    R, t = relative_pose(ref.viewmat, nbr.viewmat)
    err = reprojection_errors(out_r.depth, out_n.depth, pix, ref.K, nbr.K, R, t)
    geo_ok = err < 1.0
    w = torch.exp(-err).detach()
    geo = (err[geo_ok].mean() if geo_ok.any() else err.sum() * 0)
    N = out_r.normal[pix[:, 1], pix[:, 0]]
    nn_ = N.norm(dim=-1).clamp_min(1e-9)
    n = N / nn_[:, None]
    d = out_r.plane_dist[pix[:, 1], pix[:, 0], 0] / nn_
    Hm = plane_homography(ref.K, nbr.K, R, t, n, d.clamp_min(1e-6))
    gray = lambda im: (0.299 * im[..., 0] + 0.587 * im[..., 1] + 0.114 * im[..., 2])
    e, inside = ncc_errors(gray(gt_r), gray(gt_n), pix, Hm)
    m = inside & geo_ok & (e < 0.9)
    ncc = (w[m] * e[m]).mean() if m.any() else e.sum() * 0
    return cfg.lambda_ncc * ncc + cfg.lambda_geo * geo, {"ncc": ncc.item(), "geo": geo.item()}


def _rng_state(gen):
    return {"torch": torch.get_rng_state(), "gen": gen.get_state()}


def train_block(plan_dir: Path, block_id: int, scene, cfg, out_dir: Path,
                progress: Optional[Callable[[dict], None]] = None, stop_at: Optional[int] = None) -> dict:
    """Train (or resume) one block. Returns the result dict also written to out_dir/result.json."""
    from core.config import train_hash
    from planner.plan import Plan
    plan_dir, out_dir = Path(plan_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = Plan.model_validate_json((plan_dir / "plan.json").read_text())
    block = plan.blocks[block_id]
    levels = plan.lv()
    tc = cfg.train
    chash = train_hash(cfg)
    phash = plan.config_hash
    dev = torch.device("cpu")
    if tc.device == "cuda" or (tc.device == "auto" and torch.cuda.is_available()):
        dev = torch.device("cuda")
    if tc.threads:
        torch.set_num_threads(tc.threads)
    test = set(scene.test_indices(cfg.scene.test_every))
    names = scene._name_to_idx()
    cam_idx = [names[n] for n in block.cameras]
    train_idx = [i for i in cam_idx if i not in test] or cam_idx
    test_idx = [names[n] for n in block.core_cameras if names[n] in test]
    T = plan.T
    views = aligned_views(scene, T, train_idx)
    preview = (aligned_views(scene, T, test_idx[:1]) or views[:1])[0]   # dashboard renders: a test view
    nbrs = neighbours(views)
    level_of = level_fn(levels)
    d_ref = math.sqrt(levels.d_min * levels.d_max)   # scene distance that normalises the flatten loss
    path = out_dir / "ckpt.pt"
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + block_id)
    torch.manual_seed(cfg.seed * 1000 + block_id)
    if path.exists():
        ck = ckpt.load(path, phash, chash)
        model = AnchorModel.from_state(ck["model"], tc.feat_dim, tc.n_offsets)
        app = Appearance(len(views), tc.appearance_dim) if tc.appearance_dim else None
        if app is not None:
            app.load_state_dict(ck["appearance"])
        opt = make_optimizer(model, app)
        opt.load_state_dict(ck["optimizer"])
        stats = DensifyStats.from_state(ck["stats"])
        start = int(ck["iteration"])
        torch.set_rng_state(ck["rng"]["torch"])
        gen.set_state(ck["rng"]["gen"])
        order = ck["order"].tolist()
        log.info("block %d: resumed at iteration %d", block_id, start)
    else:
        with np.load(plan_dir / block.anchor_file) as z:
            xyz, lev = torch.from_numpy(z["xyz"]).float(), torch.from_numpy(z["level"].astype(np.int64))
        model = AnchorModel(xyz, lev, torch.from_numpy(levels.voxel(lev.numpy())).float(), tc.feat_dim, tc.n_offsets)
        app = Appearance(len(views), tc.appearance_dim) if tc.appearance_dim else None
        opt = make_optimizer(model, app)
        stats = DensifyStats(model.num_anchors, tc.n_offsets)
        start, order = 0, []
    resumed_from = start
    total = tc.iterations
    d_from, d_until = int(tc.densify_from * total), int(tc.densify_until * total)
    local_from, mv_from = int(tc.local_from * total), int(tc.multiview_from * total)
    flat_from = int(tc.flatten_from * total)
    t0 = time.perf_counter()
    last_log = (start, t0)
    info = {}

    def save_ckpt(it):
        ckpt.save(path, {"plan_hash": phash, "config_hash": chash, "block_id": block_id, "iteration": it,
                         "model": model.state_dict(), "appearance": app.state_dict() if app else {},
                         "optimizer": opt.state_dict(), "stats": stats.state(), "rng": _rng_state(gen),
                         "order": torch.tensor(order, dtype=torch.long),
                         "levels": plan.levels.model_dump(), "alignment": plan.alignment})
        if progress:
            progress({"event": "checkpoint", "iteration": it, "path": str(path)})
            with torch.no_grad():
                _, o = render_view(model, preview, level_of)
            n = o.normal / o.normal.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            progress({"event": "render", "iteration": it, "color": o.image.numpy(), "depth": o.depth[..., 0].numpy(),
                      "normal": n.numpy()})

    for it in range(start, total):
        if stop_at is not None and it >= stop_at:
            return {"stopped_at": it}
        set_lr(opt, it, total)
        if not order:
            order = torch.randperm(len(views), generator=gen).tolist()
        slot = order.pop()
        v = views[slot]
        gt = torch.from_numpy(scene.image(v.index))
        dec, out = render_view(model, v, level_of)
        out.means2d.retain_grad()
        img = out.image
        img_a = app(img, slot) if app is not None else img
        l1 = (img_a - gt).abs().mean()
        l_ssim = 1 - ssim(img, gt)
        loss = l1 + tc.lambda_app_ssim * l_ssim
        lf = flatten_loss(dec.scales) / d_ref
        # the decoders are shared by all anchors: flattening from the first iteration can push
        # every anchor's opacity below zero before colours fit, so it starts late and ramps in
        ramp = min(1.0, max(0.0, (it - flat_from) / max(1, flat_from)))
        loss = loss + tc.lambda_flatten * ramp * lf
        terms = {"l1": l1.item(), "ssim": l_ssim.item(), "flatten": lf.item()}
        if it >= local_from and tc.lambda_local > 0:
            ll = local_consistency_loss(out.normal, out.depth, v.K, gt, out.alpha)
            loss = loss + tc.lambda_local * ll
            terms["local"] = ll.item()
        if it >= mv_from and (tc.lambda_ncc > 0 or tc.lambda_geo > 0) and nbrs[slot] and it % 2 == 0:
            j = nbrs[slot][int(torch.randint(len(nbrs[slot]), (1,), generator=gen))]
            lm, mt = multiview_loss(model, v, views[j], out, level_of, gt,
                                    torch.from_numpy(scene.image(views[j].index)), tc, gen)
            loss = loss + lm
            terms.update(mt)
        loss.backward()
        if out.means2d.grad is not None and d_from <= it < d_until:
            stats.update(dec, out.means2d.grad, out.visible, v.width, v.height)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if d_from < it < d_until and it % tc.densify_every == 0:
            info = grow_and_prune(model, opt, stats, levels, tc.densify_every, tc.grad_threshold, tc.prune_opacity)
        done = it + 1
        if progress and (done % tc.log_every == 0 or done == total):
            now = time.perf_counter()
            progress({"event": "progress", "iteration": done, "total": total, "loss": loss.item(),
                      **terms, "psnr": psnr(img.detach(), gt), "gaussians": int(len(dec.means)),
                      "anchors": model.num_anchors, "it_per_s": (done - last_log[0]) / max(now - last_log[1], 1e-9)})
            last_log = (done, now)
        if done % tc.checkpoint_every == 0 and done < total:
            save_ckpt(done)
    save_ckpt(total)
    ev = evaluate_views(model, aligned_views(scene, T, test_idx), level_of, scene)
    result = {"block_id": block_id, "iterations": total, "resumed_from": resumed_from,
              "train_seconds": time.perf_counter() - t0, "anchors": model.num_anchors,
              "train_cameras": len(views), "test_views": ev["views"], "test_psnr": ev["psnr"],
              "plan_hash": phash, "config_hash": chash, "checkpoint": str(path)}
    write_json(out_dir / "result.json", result)
    return result


@torch.no_grad()
def evaluate_views(model, views, level_of, scene) -> dict:
    ps = []
    for v in views:
        _, out = render_view(model, v, level_of)
        ps.append(psnr(out.image, torch.from_numpy(scene.image(v.index))))
    return {"views": [scene.cameras[v.index].name for v in views], "psnr": float(np.mean(ps)) if ps else None,
            "psnr_per_view": ps}


def load_block_model(out_dir: Path, cfg) -> tuple[AnchorModel, dict]:
    ck = ckpt.load(Path(out_dir) / "ckpt.pt")
    return AnchorModel.from_state(ck["model"], cfg.train.feat_dim, cfg.train.n_offsets), ck
