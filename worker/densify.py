"""Anchor growing and pruning on the Octree-GS schedule. Statistics accumulate per offset (2D
gradient norm of the projected centre) and per anchor (opacity); every `every` iterations new
anchors are grown where offsets have large gradients (threshold scaled per level by fork^(0.2 l)),
at that level's voxel grid, and anchors with low mean opacity are pruned."""

from __future__ import annotations

from typing import Callable

import torch

from .optim import replace_rows


class DensifyStats:
    def __init__(self, n_anchors: int, n_offsets: int, device=None):
        self.n, self.device = n_offsets, torch.device(device or "cpu")
        self.grad = torch.zeros(n_anchors, n_offsets, device=self.device)
        self.denom = torch.zeros(n_anchors, n_offsets, device=self.device)
        self.opacity = torch.zeros(n_anchors, device=self.device)
        self.anchor_denom = torch.zeros(n_anchors, device=self.device)

    def to(self, device) -> "DensifyStats":
        self.device = torch.device(device)
        for k in ("grad", "denom", "opacity", "anchor_denom"):
            setattr(self, k, getattr(self, k).to(self.device))
        return self

    def state(self) -> dict:
        return {"grad": self.grad, "denom": self.denom, "opacity": self.opacity, "anchor_denom": self.anchor_denom}

    @classmethod
    def from_state(cls, s: dict) -> "DensifyStats":
        d = cls(0, s["grad"].shape[1])
        d.grad, d.denom, d.opacity, d.anchor_denom = s["grad"], s["denom"], s["opacity"], s["anchor_denom"]
        return d

    @torch.no_grad()
    def update(self, dec, means2d_grad: torch.Tensor, visible: torch.Tensor, width: int, height: int):
        idx = dec.anchor_vis
        self.opacity[idx] += dec.opacity_all.clamp_min(0).sum(1)
        self.anchor_denom[idx] += 1
        g = torch.zeros(len(idx), self.n, device=self.device)
        v = torch.zeros(len(idx), self.n, device=self.device)
        # gradient in NDC-like units as 3DGS: scale pixel gradients by half the image size
        half = means2d_grad.new_tensor([width / 2, height / 2])
        gn = (means2d_grad * half).norm(dim=-1)
        g[dec.offset_mask] = gn * visible
        v[dec.offset_mask] = visible.float()
        self.grad[idx] += g
        self.denom[idx] += v

    def reset(self, n_anchors: int):
        self.__init__(n_anchors, self.n, self.device)


def _not_in(keys: torch.Tensor, existing: torch.Tensor) -> torch.Tensor:
    """Rows of `keys` [U,3] (unique) that are not rows of `existing` [E,3]; vectorised, any device."""
    if len(existing) == 0:
        return torch.ones(len(keys), dtype=torch.bool, device=keys.device)
    _, inv = torch.unique(torch.cat([existing, keys]), dim=0, return_inverse=True)
    return ~torch.isin(inv[len(existing) :], inv[: len(existing)])


def _candidates(model, levels, mean_grad, grad_threshold: float, finest) -> list[tuple]:
    """New anchors where offsets' mean gradients pass the threshold (at their own level and, at
    twice the threshold, one level finer), one per fresh lattice cell of the planner's lattice:
    [(centres, level, parent features, score, parent normal)] per level and pass."""
    K, fork = levels.K, levels.fork
    lev = model.level
    sc = torch.exp(model.scaling.data)
    pos = model.xyz[:, None] + model.offsets.data * sc[:, None, :3]  # [A,n,3]
    found = []
    existing = {l: levels.keys(model.xyz[lev == l], l) for l in range(K)}  # the planner's lattice
    for dl, mult in ((0, 1.0), (1, 2.0)):
        thr = grad_threshold * mult * (fork ** (0.2 * lev.float()))
        cand = mean_grad > thr[:, None]
        a_idx, o_idx = torch.nonzero(cand, as_tuple=True)
        if len(a_idx) == 0:
            continue
        tl = (lev[a_idx] + dl).clamp(max=K - 1)
        if finest is not None:
            renders = tl <= finest(pos[a_idx, o_idx])
            a_idx, o_idx, tl = a_idx[renders], o_idx[renders], tl[renders]
        for l in tl.unique().tolist():
            sel = tl == l
            keys = levels.keys(pos[a_idx[sel], o_idx[sel]], l)
            uk, inv = torch.unique(keys, dim=0, return_inverse=True)
            first = torch.full((len(uk),), len(inv), dtype=torch.long, device=inv.device).scatter_reduce(
                0, inv, torch.arange(len(inv), device=inv.device), "amin"
            )
            fresh = _not_in(uk, existing[l])
            if not fresh.any():
                continue
            existing[l] = torch.cat([existing[l], uk[fresh]])
            pa, po = a_idx[sel][first[fresh]], o_idx[sel][first[fresh]]
            found.append(
                (
                    levels.centres(uk[fresh], l),
                    torch.full((int(fresh.sum()),), l, dtype=torch.long, device=uk.device),
                    model.anchor_feat.data[pa],
                    mean_grad[pa, po],
                    model.normal[pa],  # the parent's surface
                )
            )
    return found


def _grow(model, opt, levels, found: list[tuple], max_anchors: int | None, A: int) -> int:
    """Add the candidates, the largest scores first when `max_anchors` leaves less room."""
    if not found:
        return 0
    xyz, lv, ft, score, nr = (torch.cat(x) for x in zip(*found))
    room = len(xyz) if max_anchors is None else max(0, max_anchors - A)
    if room < len(xyz):
        top = torch.argsort(score, descending=True)[:room]
        xyz, lv, ft, nr = xyz[top], lv[top], ft[top], nr[top]
    if not len(xyz):
        return 0
    rows = model.extend(xyz, lv, ft, levels.v0 / levels.fork ** lv.float(), nr)
    replace_rows(opt, model, None, rows)
    return len(xyz)


def _prune(model, opt, stats: DensifyStats, A: int, min_seen: float, prune_opacity: float, min_anchors: int) -> int:
    """Remove the anchors seen often enough whose mean opacity stayed low (never below `min_anchors`)."""
    n_total = model.num_anchors
    seen = torch.zeros(n_total, device=stats.device)
    op = torch.zeros(n_total, device=stats.device)
    seen[:A] = stats.anchor_denom
    op[:A] = stats.opacity
    low = (seen > min_seen) & (op / seen.clamp_min(1) < prune_opacity)
    if (n_total - low.sum()) < min_anchors:
        low[:] = False
    pruned = int(low.sum())
    if pruned:
        keep = ~low
        model.keep_anchors(keep)
        replace_rows(opt, model, keep, None)
    return pruned


@torch.no_grad()
def grow_and_prune(
    model,
    opt,
    stats: DensifyStats,
    levels,
    every: int,
    grad_threshold: float,
    prune_opacity: float,
    min_anchors: int = 16,
    max_anchors: int | None = None,
    finest: Callable[[torch.Tensor], torch.Tensor] | None = None,
    min_seen: float | None = None,
) -> dict:
    """One densification step. Returns counts of grown and pruned anchors. With `max_anchors`,
    growth fills only the room left below it, with the candidates of largest gradient.
    `finest(points [N,3]) -> [N]` is the finest level any training camera renders at those points:
    an anchor grown finer than that is never rendered, never trained and never pruned (it only
    takes room under the cap), so none is grown there. An offset's gradient (an anchor's opacity)
    is trusted once it was seen in more than `min_seen` of the window's renders (default 40 % of
    them, Scaffold-GS's rule)."""
    A = model.num_anchors
    min_seen = every * 0.4 if min_seen is None else min_seen
    ok = stats.denom > min_seen
    mean_grad = torch.where(ok, stats.grad / stats.denom.clamp_min(1), torch.zeros_like(stats.grad))
    found = _candidates(model, levels, mean_grad, grad_threshold, finest)
    grown = _grow(model, opt, levels, found, max_anchors, A)
    pruned = _prune(model, opt, stats, A, min_seen, prune_opacity, min_anchors)
    stats.reset(model.num_anchors)
    return {"grown": grown, "pruned": pruned, "anchors": model.num_anchors}
