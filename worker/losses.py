"""Training losses (METHOD.md sections 2 and 4). Images are [H,W,C] tensors; camera-space
quantities follow the renderer: x right, y down, z forward, normals facing the camera."""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor


def _gauss1d(size=11, sigma=1.5, dtype=torch.float32):
    x = torch.arange(size, dtype=dtype) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def masked_mean(x: Tensor, mask: Optional[Tensor]) -> Tensor:
    """Mean of `x` [H,W,C] over the pixels where `mask` [H,W,1] is 1 (all pixels without one)."""
    if mask is None:
        return x.mean()
    return (x * mask).sum() / (mask.sum() * x.shape[-1]).clamp_min(1)


def ssim(a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
    """Mean SSIM of two [H,W,C] images in [0,1] (11x11 Gaussian window as 3DGS, applied as two
    separable 1-D convolutions), over the pixels of `mask` [H,W,1] when given."""
    C = a.shape[-1]
    g = _gauss1d(dtype=a.dtype).to(a.device)
    wx, wy = g.reshape(1, 1, 1, 11).repeat(C, 1, 1, 1), g.reshape(1, 1, 11, 1).repeat(C, 1, 1, 1)
    x, y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    f = lambda t: F.conv2d(F.conv2d(t, wx, padding=(0, 5), groups=C), wy, padding=(5, 0), groups=C)
    mx, my = f(x), f(y)
    sxx, syy, sxy = f(x * x) - mx**2, f(y * y) - my**2, f(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    return masked_mean(s[0].permute(1, 2, 0), mask)


def psnr(a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> float:
    """PSNR in dB of two images in [0,1] (over `mask`'s pixels when given); a host read-back, so
    only at log and evaluation points."""
    mse = masked_mean((a.clamp(0, 1) - b) ** 2, mask).item()
    return float(10 * torch.log10(torch.tensor(1.0 / max(mse, 1e-12))))


def flatten_loss(scales: Tensor) -> Tensor:
    """PGSR: mean of every Gaussian's smallest scale, so they become planes."""
    if len(scales) == 0:
        return scales.sum()
    return scales.min(dim=-1).values.mean()


def needle_loss(scales: Tensor, max_ratio: float) -> Tensor:
    """Mean excess of log(largest / middle scale) over log(max_ratio). Flat discs (two large
    axes) are what the flatten loss and the mesh want; needles (one large axis) are what few
    nadir photos of a canopy leave: thin enough to fit every training view, they show as
    spikes from any other (at 3,000 iterations on Brighton, 1 % of the Gaussians were 180x
    longer than wide)."""
    if len(scales) == 0:
        return scales.sum()
    s = scales.sort(dim=-1).values
    return torch.relu(torch.log(s[:, 2] / s[:, 1].clamp_min(1e-12)) - math.log(max_ratio)).mean()


def pixel_rays(K: Tensor, H: int, W: int) -> Tensor:
    u = (torch.arange(W, dtype=K.dtype, device=K.device) + 0.5 - K[0, 2]) / K[0, 0]
    v = (torch.arange(H, dtype=K.dtype, device=K.device) + 0.5 - K[1, 2]) / K[1, 1]
    return torch.stack(
        [u[None].expand(H, W), v[:, None].expand(H, W), torch.ones(H, W, dtype=K.dtype, device=K.device)], -1
    )


def depth_to_normal(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-space normals [H,W,3] of the depth map's surface (central differences, facing the
    camera); zero on the one-pixel border."""
    H, W, _ = depth.shape
    P = depth * pixel_rays(K, H, W)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    n = torch.cross(dx, dy, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where((n * P[1:-1, 1:-1]).sum(-1, keepdim=True) > 0, -n, n)
    return F.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def edge_weight(gt: Tensor, mask: Optional[Tensor] = None) -> Tensor:
    """PGSR's (1 - normalised image gradient)^2: trust the normal prior away from image edges
    (normalised over the unmasked pixels: a masked car's edges do not set the scale)."""
    g = gt.mean(-1)
    gx = F.pad((g[:, 2:] - g[:, :-2]).abs(), (1, 1, 0, 0))
    gy = F.pad((g[2:, :] - g[:-2, :]).abs(), (0, 0, 1, 1))
    m = gx + gy
    if mask is not None:
        m = m * mask[..., 0]
    m = m / m.max().clamp_min(1e-12)
    return ((1 - m).clamp(0, 1) ** 2)[..., None]


def local_consistency_loss(
    normal: Tensor, depth: Tensor, K: Tensor, gt: Tensor, alpha: Tensor, mask: Optional[Tensor] = None
) -> Tensor:
    """|n_rendered - n_from_depth| weighted by the edge term, over covered (and unmasked) pixels."""
    n_r = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n_d = depth_to_normal(depth, K)
    valid = ((alpha > 0.5) & (depth > 0)).to(depth.dtype)
    valid = valid * (n_d.norm(dim=-1, keepdim=True) > 0.5)
    if mask is not None:
        valid = valid * mask
    w = edge_weight(gt, mask) * valid
    return (w * (n_r - n_d).abs().sum(-1, keepdim=True)).sum() / valid.sum().clamp_min(1)


def gaussian_normals(quats: Tensor, scales: Tensor) -> Tensor:
    """[N,3] unit normal of each Gaussian: the rotation's axis of its smallest scale."""
    from .render import quat_to_rotmat

    R = quat_to_rotmat(quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12))
    ax = scales.detach().argmin(-1)
    return R.gather(2, ax[:, None, None].expand(-1, 3, 1))[..., 0]


def normal_prior_loss(quats: Tensor, scales: Tensor, prior: Tensor) -> Tensor:
    """Mean 1 - |n . prior| over the Gaussians whose anchor has a prior normal (|prior| = 1; 0 =
    none): orients each Gaussian's flat axis along the SfM surface, either side of it."""
    known = prior.norm(dim=-1) > 0.5
    e = 1 - (gaussian_normals(quats, scales) * prior).sum(-1).abs()
    return torch.where(known, e, 0.0).sum() / known.sum().clamp_min(1)


def weighted_geo(err: Tensor, ok: Tensor) -> Tensor:
    """PGSR's multi-view geometric term: forward-backward reprojection errors weighted by
    exp(-error) (detached), over the pixels `ok` keeps; a large error is most likely occlusion in
    the neighbour, which the weight discounts. Masked sums, no data-dependent branch."""
    w = torch.where(ok, torch.exp(-err).detach(), 0.0)
    return (w * torch.where(ok, err, 0.0)).sum() / w.sum().clamp_min(1e-6)


def relative_pose(vm_ref: Tensor, vm_nbr: Tensor):
    """R, t mapping reference-camera coordinates to neighbour-camera coordinates."""
    M = vm_nbr @ torch.linalg.inv(vm_ref)
    return M[:3, :3], M[:3, 3]


def plane_homography(K_r: Tensor, K_n: Tensor, R: Tensor, t: Tensor, n: Tensor, d: Tensor) -> Tensor:
    """H = K_n (R - t n^T / d) K_r^-1 per pixel: maps reference pixels on the plane
    n^T X = -d (camera-facing unit normal n, distance d > 0) into the neighbour."""
    A = R[None] - t[None, :, None] * n[:, None, :] / d[:, None, None]
    return K_n[None] @ A @ torch.linalg.inv(K_r)[None]


def _sample(img: Tensor, xy: Tensor) -> Tensor:
    """Bilinear sample of img [H,W,C] at pixel coords xy [...,2] (pixel centres at +0.5)."""
    H, W, C = img.shape
    g = torch.stack([xy[..., 0] / W * 2 - 1, xy[..., 1] / H * 2 - 1], -1)
    out = F.grid_sample(
        img.permute(2, 0, 1)[None], g.reshape(1, -1, 1, 2), mode="bilinear", padding_mode="border", align_corners=False
    )
    return out[0, :, :, 0].T.reshape(xy.shape[:-1] + (C,))


def ncc_errors(
    gray_r: Tensor, gray_n: Tensor, pix: Tensor, Hm: Tensor, patch: int = 7, mask_n: Optional[Tensor] = None
):
    """1 - NCC of patch x patch windows around reference pixels `pix` [P,2] (integer pixel
    indices) and their homography warps; also returns whether the warp lands inside (and,
    with the neighbour's `mask_n` [H,W,1], wholly on its unmasked pixels)."""
    h = patch // 2
    o = torch.arange(-h, h + 1, dtype=Hm.dtype, device=Hm.device)
    oy, ox = torch.meshgrid(o, o, indexing="ij")
    offs = torch.stack([ox.reshape(-1), oy.reshape(-1)], -1)  # [S,2]
    pts = pix[:, None, :].to(Hm.dtype) + 0.5 + offs[None]  # [P,S,2]
    ref = _sample(gray_r[..., None], pts)[..., 0]
    ph = torch.cat([pts, torch.ones_like(pts[..., :1])], -1) @ Hm.transpose(1, 2)
    z = ph[..., 2:3]
    warped = ph[..., :2] / torch.where(z.abs() < 1e-8, torch.full_like(z, 1e-8), z)
    Hh, Ww = gray_n.shape
    inside = (
        (warped[..., 0] >= 0) & (warped[..., 0] < Ww) & (warped[..., 1] >= 0) & (warped[..., 1] < Hh) & (z[..., 0] > 0)
    ).all(1)
    if mask_n is not None:
        inside = inside & (_sample(mask_n, warped)[..., 0] > 0.999).all(1)
    nb = _sample(gray_n[..., None], warped)[..., 0]
    rc, nc = ref - ref.mean(1, keepdim=True), nb - nb.mean(1, keepdim=True)
    ncc = (rc * nc).sum(1) / ((rc**2).sum(1) * (nc**2).sum(1) + 1e-8).sqrt()
    return (1 - ncc).clamp(0, 2), inside


def reprojection_errors(
    depth_r: Tensor, depth_n: Tensor, pix: Tensor, K_r: Tensor, K_n: Tensor, R: Tensor, t: Tensor
) -> Tensor:
    """Forward-backward reprojection error (pixels) of reference pixels through both depth maps."""
    p = pix.to(K_r.dtype) + 0.5
    d = depth_r[pix[:, 1], pix[:, 0], 0]
    X = d[:, None] * torch.cat([p, torch.ones_like(p[:, :1])], -1) @ torch.linalg.inv(K_r).T
    Xn = X @ R.T + t
    pn = Xn @ K_n.T
    pn = pn[:, :2] / pn[:, 2:3].clamp_min(1e-8)
    dn = _sample(depth_n, pn)[:, 0]
    Xn2 = dn[:, None] * torch.cat([pn, torch.ones_like(pn[:, :1])], -1) @ torch.linalg.inv(K_n).T
    Xr2 = (Xn2 - t) @ R
    pr = Xr2 @ K_r.T
    pr = pr[:, :2] / pr[:, 2:3].clamp_min(1e-8)
    H, W, _ = depth_n.shape
    err = (pr - p).norm(dim=-1)
    outside = (pn[:, 0] < 0) | (pn[:, 0] >= W) | (pn[:, 1] < 0) | (pn[:, 1] >= H) | (Xn[:, 2] <= 0) | (dn <= 0)
    return torch.where(outside, torch.full_like(err, 1e3), err)
