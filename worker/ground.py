"""The ground plane and the far field beyond it.

An oblique photo (a kite flight, a drone looking ahead) shows sky, the horizon and fields
kilometres away. Nothing in a block can explain them: no SfM point lies there, and anchors seeded
along those rays sit at made-up depths and show up as floaters in other views. So a pixel whose
ray misses the ground plane, or meets it farther than `max_range` times the camera's height above
it, is far field, unless an anchor projects near it (the top of a tower or a tree seen from low
down rises above the horizon, and has anchors). With `train.skip_far_field` training leaves far
pixels out (like masked ones); the merged model shows the ground backdrop's sky map there
(`merger.backdrop`), the photos' colours by direction. Straight-down surveys have none."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .losses import pixel_rays

MAX_RANGE = 10.0  # camera heights: past this a ground hit is far field (5.7 deg under the horizon)


def default_cell(longest: int) -> int:
    """Image cell (pixels) of the coverage seeding and the far field's anchor test, for photos whose
    long side is `longest` pixels (train.coverage_cell overrides it): 1/25 of it, at least 4."""
    return max(4, round(longest / 25))


def ground_height(points_aligned: np.ndarray) -> float:
    """The ground plane's height in the plan's aligned frame (z up): the SfM points' median."""
    return float(np.median(points_aligned[:, 2])) if len(points_aligned) else 0.0


def ground_hits(view, height: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per pixel of `view` (aligned frame): aligned ray directions [H,W,3] (camera z = 1), the ray
    parameter to the plane z = height [H,W], and the hit's x, y [H,W] each."""
    dt = torch.float32
    K, R = view.K.to(dt), view.viewmat[:3, :3].to(dt)
    d = pixel_rays(K, view.height, view.width) @ R  # camera -> aligned (R orthonormal)
    c = view.center.to(dt)
    dz = d[..., 2]
    lam = (height - c[2]) / torch.where(dz.abs() < 1e-9, torch.full_like(dz, -1e-9), dz)
    return d, lam, c[0] + lam * d[..., 0], c[1] + lam * d[..., 1]


def near_cells(xyz: Tensor, view, cell: int) -> Tensor:
    """[ceil(H/cell), ceil(W/cell)] bool: the image cells of `view` that a point of `xyz` [N,3]
    (aligned frame) in front of the camera projects into, and their 8 neighbours."""
    h, w = -(-view.height // cell), -(-view.width // cell)
    vm, K = view.viewmat.to(xyz), view.K.to(xyz)
    pc = xyz @ vm[:3, :3].T + vm[:3, 3]
    z = pc[:, 2]
    front = z > 1e-6
    u = K[0, 0] * pc[front, 0] / z[front] + K[0, 2]
    v = K[1, 1] * pc[front, 1] / z[front] + K[1, 2]
    inside = (u >= 0) & (u < view.width) & (v >= 0) & (v < view.height)
    hit = torch.zeros(h * w, device=xyz.device)
    hit[(v[inside] // cell).long() * w + (u[inside] // cell).long()] = 1.0
    return F.max_pool2d(hit.view(1, 1, h, w), 3, stride=1, padding=1)[0, 0] > 0


def far_field(
    view,
    height: float,
    anchors: Tensor | None,
    cell: int | None = None,
    max_range: float = MAX_RANGE,
    near: Tensor | None = None,
) -> Tensor:
    """[H,W] bool: `far_pixels` less the cells (of `cell` pixels, default `default_cell`) that
    anchors [N,3] (aligned frame) lie near; `near` = those cells (`near_cells`) if known."""
    far = far_pixels(view, height, max_range)
    if not far.any() or (near is None and (anchors is None or len(anchors) == 0)):
        return far
    cell = cell or default_cell(max(view.width, view.height))
    if near is None:
        near = near_cells(anchors.to(far.device, torch.float32), view, cell)
    near = near.to(far.device).repeat_interleave(cell, 0).repeat_interleave(cell, 1)[: view.height, : view.width]
    return far & ~near


def far_pixels(view, height: float, max_range: float = MAX_RANGE) -> Tensor:
    """[H,W] bool: the pixels of `view` whose ray misses the ground plane z = height or meets it
    farther (horizontally) than `max_range` times the camera's height above it."""
    _, lam, x, y = ground_hits(view, height)
    c = view.center.to(torch.float32)
    reach = max_range * (c[2] - height).abs()
    return (lam <= 0) | ((x - c[0]) ** 2 + (y - c[1]) ** 2 > reach**2)
