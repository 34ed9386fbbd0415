"""Reference compositing for tests: gsplat's pure-PyTorch projection plus a dense PyTorch
stand-in for its CUDA-only `rasterize_to_indices_in_range` + `accumulate` (same tile binning,
depth order, 1/255 skip, 0.999 clamp and T <= 1e-4 stop). Autograd gives its gradients."""

import torch
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci


def reference_project(means, quats, scales, viewmat, K, W, H):
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False, triu=False)
    radii, means2d, depths, conics, _ = _fully_fused_projection(means, covars, viewmat[None], K[None], W, H)
    return radii[0], means2d[0], depths[0], conics[0]


def reference_composite(means2d, conics, opacities, colors, radii, depths, W, H, tile=16):
    dt = means2d.dtype
    tw, th = (W + tile - 1) // tile, (H + tile - 1) // tile
    tmin = torch.floor(means2d.detach() / tile - radii / tile).int()
    tmax = torch.ceil(means2d.detach() / tile + radii / tile).int()
    tmin[:, 0].clamp_(0, tw)
    tmax[:, 0].clamp_(0, tw)
    tmin[:, 1].clamp_(0, th)
    tmax[:, 1].clamp_(0, th)
    order = torch.argsort(depths.detach(), stable=True)
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    px = (xs.reshape(-1) + 0.5).to(dt)
    py = (ys.reshape(-1) + 0.5).to(dt)
    ptx, pty = xs.reshape(-1) // tile, ys.reshape(-1) // tile
    m, c, o, col = means2d[order], conics[order], opacities[order], colors[order]
    tmn, tmx, rr = tmin[order], tmax[order], radii[order]
    member = (
        (ptx[:, None] >= tmn[None, :, 0])
        & (ptx[:, None] < tmx[None, :, 0])
        & (pty[:, None] >= tmn[None, :, 1])
        & (pty[:, None] < tmx[None, :, 1])
        & (rr > 0).all(-1)[None]
    )
    dx = m[None, :, 0] - px[:, None]
    dy = m[None, :, 1] - py[:, None]
    sigma = 0.5 * (c[None, :, 0] * dx**2 + c[None, :, 2] * dy**2) + c[None, :, 1] * dx * dy
    alpha = torch.clamp_max(o[None] * torch.exp(-sigma), 0.999)
    use = member & (sigma >= 0) & (alpha >= 1 / 255)
    alpha = torch.where(use, alpha, torch.zeros_like(alpha))
    T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
    stop = (T * (1 - alpha) <= 1e-4) & use
    stopped = torch.cumsum(stop.int(), 1) > 0  # this one and all behind it are dropped
    alpha = torch.where(stopped, torch.zeros_like(alpha), alpha)
    T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
    w = alpha * T
    img = (w @ col).reshape(H, W, -1)
    acc = w.sum(1).reshape(H, W, 1)
    return img, acc


def reference_composite_tiled(means2d, conics, opacities, colors, radii, depths, W, H, tile=16):
    """The same reference, one tile at a time (memory O(tile pixels x tile Gaussians)): the
    pure-PyTorch path timed against the native kernel in bench/render_cpu.py."""
    dt = means2d.dtype
    tw, th = (W + tile - 1) // tile, (H + tile - 1) // tile
    with torch.no_grad():
        tmin = torch.floor(means2d / tile - radii / tile).int()
        tmax = torch.ceil(means2d / tile + radii / tile).int()
        tmin[:, 0].clamp_(0, tw)
        tmax[:, 0].clamp_(0, tw)
        tmin[:, 1].clamp_(0, th)
        tmax[:, 1].clamp_(0, th)
        vis = (radii > 0).all(-1)
        order = torch.argsort(depths, stable=True)
        order = order[vis[order]]
    C = colors.shape[1]
    rows = []
    for ty in range(th):
        row = []
        for tx in range(tw):
            sel = order[(tmin[order, 0] <= tx) & (tmax[order, 0] > tx) & (tmin[order, 1] <= ty) & (tmax[order, 1] > ty)]
            ys, xs = torch.meshgrid(
                torch.arange(ty * tile, min(H, (ty + 1) * tile)),
                torch.arange(tx * tile, min(W, (tx + 1) * tile)),
                indexing="ij",
            )
            h, w = ys.shape
            px = (xs.reshape(-1) + 0.5).to(dt)
            py = (ys.reshape(-1) + 0.5).to(dt)
            m, c, o, col = means2d[sel], conics[sel], opacities[sel], colors[sel]
            dx = m[None, :, 0] - px[:, None]
            dy = m[None, :, 1] - py[:, None]
            sigma = 0.5 * (c[None, :, 0] * dx**2 + c[None, :, 2] * dy**2) + c[None, :, 1] * dx * dy
            alpha = torch.clamp_max(o[None] * torch.exp(-sigma), 0.999)
            use = (sigma >= 0) & (alpha >= 1 / 255)
            alpha = torch.where(use, alpha, torch.zeros_like(alpha))
            T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
            stopped = torch.cumsum(((T * (1 - alpha) <= 1e-4) & use).int(), 1) > 0
            alpha = torch.where(stopped, torch.zeros_like(alpha), alpha)
            T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
            wgt = alpha * T
            row.append(torch.cat([wgt @ col, wgt.sum(1, keepdim=True)], 1).reshape(h, w, C + 1))
        rows.append(torch.cat(row, 1))
    out = torch.cat(rows, 0)
    return out[..., :C], out[..., C:]
