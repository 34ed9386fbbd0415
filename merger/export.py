"""Faithful export: the merged anchor model as plain 3DGS splats that look in a viewer as the
model looks in our eval.

The model decodes its Gaussians per view (the MLPs see the view direction) and renders, per
camera, the levels of detail up to L(d). A splat file has one fixed set of Gaussians with
view-dependent colour as spherical harmonics, so per anchor:
- the level of detail is the one the training cameras render there: an anchor is exported when
  its level is at most the median of L(d) over the training cameras that see it (`lod="auto"`;
  `"finest"` keeps every level, as the closest camera would render);
- geometry and opacity are decoded for the mean direction from which those cameras see it;
- colour is fitted as SH of degree 0..3 by least squares over those cameras' directions, each
  colour decoded as the model decodes it for that camera (ridge on the higher bands, so an
  anchor seen from few directions keeps a plain colour).
Directions are fitted in the world frame of the PLY, where a viewer evaluates them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal, Optional

import numpy as np
import torch
from torch import Tensor

from .sh import eval_sh, n_coeffs, sh_basis

Lod = Literal["auto", "finest"]


@dataclass
class Camera:
    """One training camera in the model's (aligned) frame."""

    center: Tensor
    viewmat: Tensor
    K: Tensor
    width: int
    height: int


def _sees(xyz: Tensor, cam: Camera) -> Tensor:
    pc = xyz @ cam.viewmat[:3, :3].T + cam.viewmat[:3, 3]
    z = pc[:, 2]
    zc = z.clamp_min(1e-6)
    u = cam.K[0, 0] * pc[:, 0] / zc + cam.K[0, 2]
    v = cam.K[1, 1] * pc[:, 1] / zc + cam.K[1, 2]
    return (z > 1e-3) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)


def _median_level(hist: Tensor) -> Tensor:
    """[A, K] counts of the level each seeing camera renders -> [A] median level (-1: unseen)."""
    n = hist.sum(1, keepdim=True)
    med = (hist.cumsum(1) >= 0.5 * n).float().argmax(1)
    return torch.where(n[:, 0] > 0, med, torch.full_like(med, -1))


# anchors exported at a time: the SH fit's normal equations take about 6 KB an anchor (its
# [B, B] and [offsets, B, 3] sums and one camera's terms), so a chunk stays near 200 MB whatever
# the size of the block; every anchor's splats depend on that anchor alone, so chunks change nothing
EXPORT_CHUNK = 32768


def export_block(model, cams: list[Camera], level_of, levels_K: int, R_world: Tensor, *args, **kw) -> dict:
    """Splats of one block's anchor model: means, quats, scales, opacities in the model's frame,
    `sh` [N, (d+1)^2, 3] on world-frame directions (`R_world` turns model-frame directions into
    the world's); the options (`sh_degree`, `lod`, `crop`: (xmin, ymin, xmax, ymax) on the
    model's ground plane, `ridge`) as `export_chunks` takes them, all of its chunks in one dict."""
    parts = list(export_chunks(model, cams, level_of, levels_K, R_world, *args, **kw))
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


@torch.no_grad()
def export_chunks(
    model,
    cams: list[Camera],
    level_of,
    levels_K: int,
    R_world: Tensor,
    sh_degree: int = 3,
    lod: Lod = "auto",
    crop: Optional[tuple[float, float, float, float]] = None,
    ridge: float = 1.0,
    chunk: Optional[int] = None,
) -> Iterator[dict]:
    """`export_block`'s splats `chunk` anchors at a time, in anchor order (at least one dict, maybe
    empty): the memory of an export is one chunk's, not the block's."""
    A, dev, chunk = len(model.xyz), model.xyz.device, chunk or EXPORT_CHUNK
    for s in range(0, max(A, 1), chunk):
        yield _export_anchors(
            model, torch.arange(s, min(A, s + chunk), device=dev), cams, level_of, levels_K, R_world, sh_degree, lod,
            crop, ridge,
        )  # fmt: skip


def _export_anchors(model, sel: Tensor, cams, level_of, levels_K, R_world, sh_degree, lod, crop, ridge) -> dict:
    xyz = model.xyz[sel]
    A, dev = len(xyz), xyz.device
    hist = torch.zeros(A, levels_K, device=dev)
    dir_sum = torch.zeros(A, 3, device=dev)
    for c in cams:
        s = torch.nonzero(_sees(xyz, c))[:, 0]
        d = xyz[s] - c.center
        dist = d.norm(dim=-1).clamp_min(1e-9)
        hist.index_put_((s, level_of(dist)), torch.ones(len(s), device=dev), accumulate=True)
        dir_sum.index_add_(0, s, d / dist[:, None])
    seen = hist.sum(1) > 0
    if lod == "auto":
        keep = model.level[sel] <= _median_level(hist).clamp_min(0)  # unseen anchors: the coarsest level
    else:
        keep = torch.ones(A, dtype=torch.bool, device=dev)
    if crop is not None:
        x0, y0, x1, y1 = crop
        keep &= (xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)
    local = torch.nonzero(keep)[:, 0]
    idx = sel[local]
    down = xyz.new_tensor([0.0, 0.0, -1.0]).expand(len(idx), 3)  # unseen: as from straight above
    mean_dir = torch.where(seen[local, None], dir_sum[local], down)
    mean_dir = mean_dir / mean_dir.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    dec = model.decode(idx, model.xyz[idx] - mean_dir)  # geometry and opacity
    sh = fit_sh(model, idx, cams, mean_dir, R_world, sh_degree, ridge)  # [a, n, B, 3]
    return {
        "means": dec.means,
        "quats": dec.quats,
        "scales": dec.scales,
        "opacities": dec.opacities,
        "sh": sh[dec.offset_mask],
        "level": model.level[idx][:, None].expand(-1, model.n_offsets)[dec.offset_mask],
    }


def fit_sh(
    model, idx: Tensor, cams: list[Camera], mean_dir: Tensor, R_world: Tensor, degree: int, ridge: float
) -> Tensor:
    """Least-squares SH per offset of the anchors `idx` over the cameras that see each anchor.
    The mean-direction colour enters as one weak observation, so an anchor no camera sees gets
    its plain colour; `ridge` x (views + 1) shrinks the bands above 0."""
    B, n, a = n_coeffs(degree), model.n_offsets, len(idx)
    xyz = model.xyz[idx]
    AtA = torch.zeros(a, B, B, device=xyz.device)
    Atb = torch.zeros(a, n, B, 3, device=xyz.device)
    views = torch.zeros(a, device=xyz.device)

    def add(rows: Tensor, dirs: Tensor, cols: Tensor, w: float = 1.0):
        Y = sh_basis(dirs @ R_world.T, degree)  # [r, B] on world directions
        AtA.index_add_(0, rows, w * Y[:, :, None] * Y[:, None, :])
        Atb.index_add_(0, rows, w * Y[:, None, :, None] * (cols - 0.5)[:, :, None, :])

    all_rows = torch.arange(a, device=xyz.device)
    add(all_rows, mean_dir, model.view_colors(idx, xyz - mean_dir), w=1e-3)
    for c in cams:
        r = torch.nonzero(_sees(xyz, c))[:, 0]
        if len(r):
            add(r, xyz[r] - c.center, model.view_colors(idx[r], c.center))
            views[r] += 1
    reg = torch.ones(B, device=xyz.device)
    reg[0] = 1e-6
    AtA = AtA + torch.diag_embed(ridge * (views[:, None] + 1) * reg)
    rhs = Atb.permute(0, 2, 1, 3).reshape(a, B, n * 3)  # one factorisation per anchor
    return torch.linalg.solve(AtA, rhs).reshape(a, B, n, 3).permute(0, 2, 1, 3)  # [a, n, B, 3]


def export_merged(
    merged, cams: list[Camera], out: np.ndarray, sh_degree: int = 3, lod: Lod = "auto", crop=None, ridge: float = 1.0
) -> dict:
    """All blocks' splats, in the model's frame (merger.ply.to_world puts them in the outputs'),
    SH on the directions of the outputs' frame: `out` is the 4x4 similarity from the model's
    frame to it (`Plan.out_from_aligned`)."""
    from core.similarity import decompose
    from worker.views import level_fn

    R_world = torch.as_tensor(decompose(out)[1], dtype=torch.float32, device=merged.device)
    parts = [
        export_block(m, cams, level_fn(merged.levels), merged.levels.K, R_world, sh_degree, lod, crop, ridge)
        for _, m in merged.blocks
    ]
    g = {k: torch.cat([p[k] for p in parts]) for k in ("means", "quats", "scales", "opacities", "sh", "level")}
    g["block"] = torch.cat([torch.full_like(p["level"], i) for (i, _), p in zip(merged.blocks, parts)])
    return g


def cameras_of(views) -> list[Camera]:
    return [Camera(v.center, v.viewmat, v.K, v.width, v.height) for v in views]


def training_cameras(scene, plan, cfg, device=None) -> list[Camera]:
    """The training cameras in the plan's frame: what the SH fit and the levels of detail of
    every export are taken over."""
    from worker.views import plan_views

    return cameras_of(plan_views(scene, plan, scene.training_indices(cfg.scene), device))


def render_splats(g: dict, viewmat: np.ndarray, K: np.ndarray, width: int, height: int, device="cpu", background=None):
    """A plain 3DGS render of PLY splats (`merger.ply.read_ply`): SH colour for the direction from
    the camera centre, sigmoid opacities and exp scales as the file stores them, no decoder; over
    `background` (RGB) where given, black otherwise."""
    from worker.render import rasterize

    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)
    vm = t(viewmat)
    center = -vm[:3, :3].T @ vm[:3, 3]
    means = t(g["means"])
    colors = eval_sh(t(g["sh"]), means - center)
    return rasterize(
        means,
        t(g["quats"]),
        t(g["scales"]),
        t(g["opacities"]),
        colors,
        vm,
        t(K),
        width,
        height,
        planar=False,
        background=None if background is None else t(background),
    )


def block_rows(model, cams: list[Camera], levels, M: np.ndarray, sh_degree: int, lod: Lod, crop=None) -> Iterator:
    """The PLY rows (`merger.ply.ply_rows`) of one block's splats in the outputs' frame (`M`:
    `Plan.out_from_aligned`), an `export_chunks` chunk at a time."""
    from core.similarity import decompose
    from worker.views import level_fn

    from .ply import ply_rows, to_world

    R_world = torch.as_tensor(decompose(M)[1], dtype=torch.float32, device=model.xyz.device)
    for e in export_chunks(model, cams, level_fn(levels), levels.K, R_world, sh_degree, lod, crop):
        yield ply_rows(to_world(e, M))


def write_splats(
    path: Path, merged, scene, cfg, plan, sh_degree: int, lod: str, crop=None, durable: bool = False, pool=None
) -> int:
    """The merged model as a standard 3DGS PLY in the outputs' frame (`Plan.world`: east-north-up
    metres with a georeference, else the input's): SH fitted over the training cameras, the
    levels of detail they render; `crop` on the plan's ground plane. Written a chunk of anchors
    at a time (`merger.ply.write_ply_parts`); `pool(sh_degree, lod, crop)`, where given, yields
    the blocks' rows from elsewhere (Ray tasks, `orchestrator.merge_tasks.RaySplats`), in any order."""
    from .ply import write_ply_parts

    if pool is not None:
        parts = pool(sh_degree, lod, crop)
    else:
        cams = training_cameras(scene, plan, cfg, merged.device)
        M = plan.out_from_aligned()
        parts = (r for _, m in merged.blocks for r in block_rows(m, cams, merged.levels, M, sh_degree, lod, crop))
    return write_ply_parts(path, parts, 3 * (n_coeffs(sh_degree) - 1), merged.background, durable)
