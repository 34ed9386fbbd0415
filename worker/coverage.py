"""Anchors where the sparse model is thin.

SIFT finds few points in forest canopy, water and even grass, so SfM anchors leave whole regions
of a real photo with nothing to explain them; densification only grows a voxel or two from an
anchor that already renders there, so those pixels stay black (test views of Brighton Beach: the
forest rendered black). Two seedings fill them:

- `seed_from_projection` (before training): each training view is cut into coarse cells; a cell
  that no anchor projects into gets one anchor on its centre's ray, at the depth filled in from
  the anchors that do project (normalised convolution that widens until every cell has a value),
  then moved along that ray to where the training photo agrees best with its neighbours
  (`sweep_depth`): the filled-in depth is the ground's around a forest, while the canopy stands
  metres above it, and anchors do not move.
- `seed_from_render` (at densification steps): cells of the current view whose rendered alpha
  stays low get anchors at the depth filled in from the rendered depth around them.

New anchors sit on their level's voxel grid (the planner's and densification's), never on top
of an existing one, with the feature of their nearest existing anchor so they start out looking
like their surroundings."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def fill_depth(depth: Tensor, weight: Tensor, max_rounds: int = 12) -> Tensor:
    """Fill the cells of `depth` [h,w] where `weight` is 0 from the weighted mean of their
    neighbourhood, widening it (3, 5, 9, 17, ... cells) until every cell has a value. Cells that
    have a value keep it. All zero weights -> all zeros."""
    if weight.sum() <= 0:
        return torch.zeros_like(depth)
    num, den = (depth * weight)[None, None], weight[None, None].to(depth.dtype)
    out = depth.clone()
    todo = weight <= 0
    r = 1
    for _ in range(max_rounds):
        if not todo.any():
            break
        k = 2 * r + 1
        n = F.avg_pool2d(F.pad(num, (r, r, r, r)), k, stride=1)[0, 0]
        d = F.avg_pool2d(F.pad(den, (r, r, r, r)), k, stride=1)[0, 0]
        ok = todo & (d > 0)
        out = torch.where(ok, n / d.clamp_min(1e-12), out)
        todo = todo & ~ok
        r *= 2
    return out


def pixel_rays(K: Tensor, viewmat: Tensor, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """World-space origin [3] and z=1 ray directions [...,3] through pixel coordinates (u, v)."""
    d = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    return -R.T @ t, d @ R  # camera centre, directions in world (R^T d)


def cell_rays(K: Tensor, viewmat: Tensor, cols: Tensor, rows: Tensor, cell: int) -> tuple[Tensor, Tensor]:
    """World-space origin [3] and z=1 ray directions [M,3] through the centres of cells (cols, rows)."""
    return pixel_rays(K, viewmat, (cols.to(K.dtype) + 0.5) * cell, (rows.to(K.dtype) + 0.5) * cell)


def level_for(z: Tensor, K: Tensor, cell: int, levels, visible_level: Tensor) -> Tensor:
    """The coarsest level whose voxel is no larger than a cell's footprint at depth z, no finer
    than what the camera at that distance renders."""
    foot = cell * z / K[0, 0]
    l = torch.floor(torch.log2(levels.v0 / foot.clamp_min(1e-9)) / math.log2(levels.fork) + 0.5)
    return torch.minimum(l.clamp(0, levels.K - 1).long(), visible_level)


def snap_new(xyz: Tensor, level: Tensor, existing_xyz: Tensor, existing_level: Tensor, levels):
    """Snap points to their level's voxel centres and drop those on an occupied voxel (or twice)."""
    from .densify import _not_in

    keep_xyz, keep_lev = [], []
    for l in level.unique().tolist():
        keys = torch.unique(levels.keys(xyz[level == l], l), dim=0)
        fresh = _not_in(keys, levels.keys(existing_xyz[existing_level == l], l))
        keep_xyz.append(levels.centres(keys[fresh], l).to(xyz.dtype))
        keep_lev.append(torch.full((int(fresh.sum()),), l, dtype=torch.long, device=xyz.device))
    if not keep_xyz:
        return xyz[:0], level[:0]
    return torch.cat(keep_xyz), torch.cat(keep_lev)


def _project(xyz: Tensor, K: Tensor, viewmat: Tensor):
    pc = xyz @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = pc[:, 2]
    zc = z.clamp_min(1e-6)
    return K[0, 0] * pc[:, 0] / zc + K[0, 2], K[1, 1] * pc[:, 1] / zc + K[1, 2], z


def _cells_masked(mask, cell: int) -> Tensor:
    """Cells of a [H,W,1] mask that are mostly masked out (nothing to explain there)."""
    return F.avg_pool2d(mask[..., 0][None, None], cell, ceil_mode=True)[0, 0] < 0.5


def _sample(gray: Tensor, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """Bilinear samples of `gray` [H,W] at pixel coordinates (u, v) (pixel centres at +0.5), and
    whether each lies inside the image."""
    H, W = gray.shape
    inside = (u >= 0.5) & (u <= W - 0.5) & (v >= 0.5) & (v <= H - 0.5)
    g = torch.stack([u / W * 2 - 1, v / H * 2 - 1], -1).reshape(1, -1, 1, 2).to(gray.dtype)
    s = F.grid_sample(gray[None, None], g, mode="bilinear", align_corners=False, padding_mode="border")
    return s.reshape(u.shape), inside


def _unmasked(mask: Tensor | None, u: Tensor, v: Tensor, like: Tensor) -> Tensor:
    """Whether the bilinear samples at (u, v) read only pixels that `mask` keeps."""
    if mask is None:
        return torch.ones(u.shape, dtype=torch.bool, device=u.device)
    m = mask[..., 0] if mask.dim() == 3 else mask
    return _sample(m.to(like), u, v)[0] > 0.999


def _ncc(a: Tensor, b: Tensor, dim: int = -1) -> Tensor:
    a = a - a.mean(dim, keepdim=True)
    b = b - b.mean(dim, keepdim=True)
    return (a * b).sum(dim) / ((a * a).sum(dim) * (b * b).sum(dim)).clamp_min(1e-12).sqrt()


@torch.no_grad()
def sweep_depth(
    z: Tensor,
    cols: Tensor,
    rows: Tensor,
    cell: int,
    ref,
    ref_gray: Tensor,
    others,
    ratios: Tensor | None = None,
    samples: int = 8,
    window: float = 2.0,
    min_ncc: float = 0.6,
    min_std: float = 0.02,
    ref_mask: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Depths [M] of the cells (cols, rows) of view `ref` moved along their rays to where the
    photo agrees best with the neighbouring photos (plane sweep, MVS-style), and which moved:
    for each depth z * ratio, a samples x samples grid over the window x cell patch centred on
    the cell, read from `ref_gray` [H,W], is compared by NCC with
    what each of `others` ((view, gray, mask) triples) sees at the same 3-D points; the best
    mean NCC wins where it reaches `min_ncc` and beats the given depth's. Cells without texture
    (std below `min_std`), or that the other photos do not see whole at every depth tried, keep
    `z`. Masks ([H,W] or [H,W,1], 1 = the pixel counts, or None): a sample that a masked pixel
    reaches (bilinear) counts as unseen, so masked pixels never move a depth."""
    if len(z) == 0 or not others:
        return z, torch.zeros_like(z, dtype=torch.bool)
    ratios = torch.linspace(0.6, 1.3, 41) if ratios is None else ratios
    ratios = torch.cat([ratios, torch.ones(1)]).to(z)  # the last one: the depth as given
    K, vm = ref.K.to(z), ref.viewmat.to(z)
    H, W = ref_gray.shape
    side = min(window * cell, W - 1.0, H - 1.0)  # the patch: centred on the cell, moved inside the image
    o = (torch.arange(samples, dtype=z.dtype, device=z.device) + 0.5) * (side / samples) - side / 2
    cu = ((cols.to(z) + 0.5) * cell).clamp(side / 2 + 0.5, W - side / 2 - 0.5)
    cv = ((rows.to(z) + 0.5) * cell).clamp(side / 2 + 0.5, H - side / 2 - 0.5)
    u = (cu[:, None, None] + o[None, None, :]).expand(-1, samples, -1).reshape(len(z), -1)
    v = (cv[:, None, None] + o[None, :, None]).expand(-1, -1, samples).reshape(len(z), -1)
    a, _ = _sample(ref_gray.to(z), u, v)  # [M,S]
    ref_ok = _unmasked(ref_mask, u, v, z)
    c, d = pixel_rays(K, vm, u, v)
    score = torch.zeros(len(ratios), len(z), dtype=z.dtype, device=z.device)
    count = torch.zeros_like(score)
    for view, gray, mask in others:
        Kn, vn, gray = view.K.to(z), view.viewmat.to(z), gray.to(z)
        for i, r in enumerate(ratios):
            X = c + (z * r)[:, None, None] * d  # [M,S,3]
            pu, pv, pz = _project(X.reshape(-1, 3), Kn, vn)
            b, inside = _sample(gray, pu.reshape(u.shape), pv.reshape(u.shape))
            ok = (inside & _unmasked(mask, pu.reshape(u.shape), pv.reshape(u.shape), z)).all(-1) & (
                pz.reshape(u.shape) > 0
            ).all(-1)
            score[i] += torch.where(ok, _ncc(a, b), torch.zeros_like(z))
            count[i] += ok.to(z.dtype)
    # only cells that the same photos see whole at every depth tried: where a candidate's patch
    # leaves a photo, the comparison would be between different evidence
    fair = (count == count.amax(0)).all(0) & (count[-1] > 0)
    score = score / count.clamp_min(1)
    best, arg = score[:-1].max(0)
    take = fair & ref_ok.all(-1) & (best >= min_ncc) & (best > score[-1]) & (a.std(-1) >= min_std)
    return torch.where(take, z * ratios[arg], z), take


@torch.no_grad()
def seed_from_projection(
    xyz: Tensor, level: Tensor, views, levels, level_of, cell: int = 16, masks=None, photo=None, nbrs=None
):
    """-> (new xyz [M,3], new levels [M]) for the cells of the training `views` that no anchor
    of (xyz, level) projects into (and that their `masks`, [H,W,1] or None each, leave in).
    With `photo` (k -> the k-th view's grey image [H,W]) and `nbrs` (k -> indices of its
    neighbouring views, nearest first), each new anchor's depth is refined by `sweep_depth`
    against the two nearest neighbours."""
    new_x, new_l = [], []
    for k, v in enumerate(views):
        K, vm = v.K.to(xyz), v.viewmat.to(xyz)
        u, w, z = _project(xyz, K, vm)
        gw, gh = math.ceil(v.width / cell), math.ceil(v.height / cell)
        inside = (z > 0.01) & (u >= 0) & (u < v.width) & (w >= 0) & (w < v.height)
        if not inside.any():
            continue
        ci = (w[inside] // cell).long() * gw + (u[inside] // cell).long()
        zs = torch.zeros(gh * gw, dtype=xyz.dtype, device=xyz.device).scatter_add_(0, ci, z[inside])
        cnt = torch.zeros(gh * gw, dtype=xyz.dtype, device=xyz.device).scatter_add_(
            0, ci, torch.ones_like(ci, dtype=xyz.dtype)
        )
        empty = (cnt == 0).reshape(gh, gw)
        if masks is not None and masks[k] is not None:
            empty &= ~_cells_masked(masks[k].to(xyz), cell)
        if not empty.any():
            continue
        depth = fill_depth((zs / cnt.clamp_min(1)).reshape(gh, gw), (cnt > 0).to(xyz.dtype).reshape(gh, gw))
        rows, cols = torch.nonzero(empty, as_tuple=True)
        zz = depth[rows, cols]
        if photo is not None and nbrs is not None and nbrs[k]:
            mk = lambda i: None if masks is None else masks[i]
            swept, sure = sweep_depth(
                zz, cols, rows, cell, v, photo(k), [(views[j], photo(j), mk(j)) for j in nbrs[k][:2]], ref_mask=mk(k)
            )
            # the cells the sweep could not settle take the ratio of the settled ones around them
            # (anchored cells count with ratio 1): a canopy's height carries into its flat spots
            ratio, w = torch.ones(gh, gw, dtype=xyz.dtype, device=xyz.device), (~empty).to(xyz.dtype)
            ratio[rows, cols] = swept / zz
            w[rows, cols] = sure.to(xyz.dtype)
            zz = zz * fill_depth(ratio * w, w)[rows, cols]
        c, d = cell_rays(K, vm, cols, rows, cell)
        p = c + zz[:, None] * d
        lv = level_for(zz, K, cell, levels, level_of((p - c).norm(dim=-1)))
        new_x.append(p)
        new_l.append(lv)
    if not new_x:
        return xyz[:0], level[:0]
    return snap_new(torch.cat(new_x), torch.cat(new_l), xyz, level, levels)


@torch.no_grad()
def seed_from_render(
    model, opt, out, v, levels, level_of, cell: int = 8, min_alpha: float = 0.5, mask=None, max_new: int | None = None
) -> int:
    """Anchors for the cells of one rendered view (`out` of `rasterize`) whose mean alpha is below
    `min_alpha` (and that `mask` leaves in), at the depth filled in from the cells that render
    opaque; at most `max_new`, the thinnest cells first. Returns how many."""
    from .optim import replace_rows

    a = out.alpha.detach()[..., 0]
    dep = torch.where(a > 0.5, out.depth.detach()[..., 0], torch.zeros_like(a))
    ok = (dep > 0).to(a.dtype)
    pa = F.avg_pool2d(a[None, None], cell, ceil_mode=True)[0, 0]
    num = F.avg_pool2d((dep * ok)[None, None], cell, ceil_mode=True)[0, 0]
    den = F.avg_pool2d(ok[None, None], cell, ceil_mode=True)[0, 0]
    thin = pa < min_alpha
    if mask is not None:
        thin &= ~_cells_masked(mask, cell)
    if not thin.any() or den.sum() <= 0:
        return 0
    depth = fill_depth(num / den.clamp_min(1e-12), (den > 0.25).to(a.dtype))
    rows, cols = torch.nonzero(thin, as_tuple=True)
    zz = depth[rows, cols]
    good = zz > 0
    rows, cols, zz = rows[good], cols[good], zz[good]
    if max_new is not None and len(zz) > max_new:
        first = pa[rows, cols].argsort()[:max_new]
        rows, cols, zz = rows[first], cols[first], zz[first]
    if len(zz) == 0:
        return 0
    K, vm = v.K.to(a), v.viewmat.to(a)
    c, d = cell_rays(K, vm, cols, rows, cell)
    p = c + zz[:, None] * d
    lv = level_for(zz, K, cell, levels, level_of((p - c).norm(dim=-1)))
    xyz, lev = snap_new(p, lv, model.xyz, model.level, levels)
    if len(xyz) == 0:
        return 0
    feat = model.anchor_feat.data[nearest(xyz, model.xyz)]
    rows_new = model.extend(xyz, lev, feat, levels.v0 / levels.fork ** lev.to(xyz.dtype))
    replace_rows(opt, model, None, rows_new)
    return len(xyz)


def nearest(q: Tensor, ref: Tensor, chunk: int = 4096) -> Tensor:
    """Index into `ref` [N,3] of the nearest point to each of `q` [M,3] (chunked cdist)."""
    if len(ref) == 0:
        return torch.zeros(len(q), dtype=torch.long, device=q.device)
    return (
        torch.cat([torch.cdist(q[i : i + chunk], ref).argmin(1) for i in range(0, len(q), chunk)])
        if len(q)
        else torch.zeros(0, dtype=torch.long, device=q.device)
    )
