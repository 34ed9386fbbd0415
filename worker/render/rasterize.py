"""A differentiable planar-Gaussian rasterizer, functional like gsplat's `rasterization()`.

Projection is plain PyTorch (autograd does its backward); compositing runs in the native CPU
kernel (`csrc/rasterize.cpp`) or in gsplat on CUDA. Besides colour it renders, with the same
blending weights, the camera-space normal N and plane distance D of PGSR, and the unbiased
depth D / -(N . r) with r = K^-1 (u, v, 1) (METHOD.md section 2). N and D are not divided by
alpha; their ratio does not need it."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

log = logging.getLogger(__name__)
EPS2D = 0.3
TILE = 16
_announced: set[str] = set()


@dataclass
class RenderOutput:
    image: Tensor  # [H,W,C] blended features
    alpha: Tensor  # [H,W,1]
    normal: Tensor  # [H,W,3] camera-space normal (alpha-weighted, not normalised)
    plane_dist: Tensor  # [H,W,1] D
    depth: Tensor  # [H,W,1] unbiased planar depth (0 where undefined)
    means2d: Tensor  # [N,2] projected centres; .retain_grad() gives densification statistics
    radii: Tensor  # [N,2] int pixel radii, 0 = not visible
    gaussian_normals: Tensor  # [N,3] camera-space normals facing the camera

    @property
    def visible(self) -> Tensor:
        return (self.radii > 0).all(-1)


def quat_to_rotmat(q: Tensor) -> Tensor:
    """(w, x, y, z) quaternions [N,4] -> rotation matrices [N,3,3]; normalises first."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(q.shape[:-1] + (3, 3))


def project(means, quats, scales, viewmat, K, width, height, eps2d=EPS2D, near=0.01, far=1e10, ortho=False):
    """gsplat's pinhole EWA projection: -> means2d, conics, depths, radii [N,2], cam points, cam
    rotations. `ortho`: an orthographic camera instead, pixel = K (x, y) with the Jacobian
    [[fx, 0, 0], [0, fy, 0]] (gsplat's ortho mode): every ray parallel to the camera's z."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    N = means.shape[0]
    pc = means @ R.T + t
    Rq = quat_to_rotmat(quats)
    # R @ X for a batch of 3x3 X as one matrix product (batched 3x3 matmuls are slow on the CPU)
    rot = lambda X: (X.transpose(1, 2).reshape(-1, 3) @ R.T).reshape(N, 3, 3).transpose(1, 2)
    Rc = rot(Rq)  # Gaussian axes in camera space
    Mc = Rc * scales[:, None, :]  # camera-space covariance = Mc Mc^T
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tx, ty, tz = pc.unbind(-1)
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_xp, lim_xn = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_yp, lim_yn = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    tzs = torch.where(tz.abs() < 1e-12, torch.full_like(tz, 1e-12), tz)
    if ortho:
        r0, r1 = fx * Mc[:, 0], fy * Mc[:, 1]
    else:
        txc = tzs * torch.clamp(tx / tzs, min=-lim_xn, max=lim_xp)
        tyc = tzs * torch.clamp(ty / tzs, min=-lim_yn, max=lim_yp)
        # rows of J @ Mc with the perspective Jacobian J = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]
        r0 = (fx / tzs)[:, None] * Mc[:, 0] - (fx * txc / tzs**2)[:, None] * Mc[:, 2]
        r1 = (fy / tzs)[:, None] * Mc[:, 1] - (fy * tyc / tzs**2)[:, None] * Mc[:, 2]
    c00 = (r0 * r0).sum(-1) + eps2d
    c01 = (r0 * r1).sum(-1)
    c11 = (r1 * r1).sum(-1) + eps2d
    cov2 = torch.stack([c00, c01, c01, c11], -1).reshape(N, 2, 2)
    det = cov2[:, 0, 0] * cov2[:, 1, 1] - cov2[:, 0, 1] * cov2[:, 1, 0]
    detc = det.clamp(min=1e-10)
    conics = torch.stack([cov2[:, 1, 1] / detc, -(cov2[:, 0, 1] + cov2[:, 1, 0]) / 2 / detc, cov2[:, 0, 0] / detc], -1)
    means2d = (
        torch.stack([fx * tx + cx, fy * ty + cy], -1)
        if ortho
        else torch.stack([fx * tx / tzs + cx, fy * ty / tzs + cy], -1)
    )
    with torch.no_grad():
        rad = torch.stack(
            [
                torch.ceil(3.33 * torch.sqrt(cov2[:, 0, 0].clamp_min(0))),
                torch.ceil(3.33 * torch.sqrt(cov2[:, 1, 1].clamp_min(0))),
            ],
            -1,
        )
        valid = (det > 0) & (tz > near) & (tz < far)
        inside = (
            (means2d[:, 0] + rad[:, 0] > 0)
            & (means2d[:, 0] - rad[:, 0] < width)
            & (means2d[:, 1] + rad[:, 1] > 0)
            & (means2d[:, 1] - rad[:, 1] < height)
        )
        rad[~(valid & inside)] = 0
        radii = rad.to(torch.int32)
    return means2d, conics, tz, radii, pc, Rc


def _native_forward(means2d, conics, opacities, colors, radii, depths, width, height, nthreads, median=False):
    """The native kernel's forward: (image [H,W,C], alpha [H,W], what backward needs, and with
    `median` the C values of the Gaussian where each pixel's transmittance first drops to 0.5
    [H,W,C], else None). Inputs on the CPU."""
    from . import native

    L = native.lib()
    dt = means2d.dtype
    suf = {torch.float32: "f32", torch.float64: "f64"}[dt]
    m, cn, op, col = (x.detach().contiguous() for x in (means2d, conics, opacities, colors))
    r, d = radii.contiguous(), depths.detach().contiguous()
    N, C = col.shape
    tw, th = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    offsets = torch.zeros(tw * th + 1, dtype=torch.int64)
    p = lambda x: x.data_ptr()
    total = getattr(L, f"giga_bin_{suf}")(N, p(m), p(r), p(d), width, height, TILE, p(offsets), None, 0, nthreads)
    ids = torch.empty(max(total, 1), dtype=torch.int32)
    getattr(L, f"giga_bin_{suf}")(N, p(m), p(r), p(d), width, height, TILE, p(offsets), p(ids), total, nthreads)
    img = torch.empty(height, width, C, dtype=dt)
    alpha = torch.empty(height, width, dtype=dt)
    last = torch.empty(height, width, dtype=torch.int64)
    med = torch.empty(height, width, C, dtype=dt) if median else None
    getattr(L, f"giga_fwd_{suf}")(
        N,
        C,
        p(m),
        p(cn),
        p(op),
        p(col),
        width,
        height,
        TILE,
        p(offsets),
        p(ids),
        p(img),
        p(alpha),
        p(last),
        None if med is None else p(med),
        nthreads,
    )
    return img, alpha, (m, cn, op, col, offsets, ids, alpha, last), med


class _CompositeCPU(torch.autograd.Function):
    """Native tile compositing; backward is the kernel's analytic gradient."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, radii, depths, width, height, nthreads):
        img, alpha, saved, _ = _native_forward(
            means2d, conics, opacities, colors, radii, depths, width, height, nthreads
        )
        ctx.save_for_backward(*saved)
        ctx.dims = (width, height, nthreads, {torch.float32: "f32", torch.float64: "f64"}[means2d.dtype])
        return img, alpha

    @staticmethod
    def backward(ctx, v_img, v_alpha):
        from . import native

        L = native.lib()
        m, cn, op, col, offsets, ids, alpha, last = ctx.saved_tensors
        width, height, nthreads, suf = ctx.dims
        N, C = col.shape
        dt = m.dtype
        v_img = (v_img if v_img is not None else torch.zeros(height, width, C, dtype=dt)).to(dt).contiguous()
        v_alpha = (v_alpha if v_alpha is not None else torch.zeros(height, width, dtype=dt)).to(dt).contiguous()
        vm, vcn = torch.empty(N, 2, dtype=dt), torch.empty(N, 3, dtype=dt)
        vo, vcol = torch.empty(N, dtype=dt), torch.empty(N, C, dtype=dt)
        p = lambda x: x.data_ptr()
        getattr(L, f"giga_bwd_{suf}")(
            N,
            C,
            p(m),
            p(cn),
            p(op),
            p(col),
            width,
            height,
            TILE,
            p(offsets),
            p(ids),
            p(alpha),
            p(last),
            p(v_img),
            p(v_alpha),
            p(vm),
            p(vcn),
            p(vo),
            p(vcol),
            nthreads,
        )
        return vm, vcn, vo, vcol, None, None, None, None, None


def _composite_gsplat(means2d, conics, opacities, colors, radii, depths, width, height):
    from gsplat.cuda._wrapper import isect_offset_encode, isect_tiles, rasterize_to_pixels

    tw, th = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    _, isect_ids, flatten_ids = isect_tiles(means2d[None], radii[None], depths[None], TILE, tw, th)
    offsets = isect_offset_encode(isect_ids, 1, tw, th)
    img, alpha = rasterize_to_pixels(
        means2d[None], conics[None], colors[None], opacities[None], width, height, TILE, offsets, flatten_ids
    )
    return img[0], alpha[0, ..., 0]


def select_backend(backend: str, device: torch.device) -> str:
    if backend == "auto":
        backend = "cpu"
        if device.type == "cuda":
            try:
                import gsplat  # noqa: F401

                backend = "gsplat"
            except ImportError:
                raise RuntimeError(
                    "tensors are on CUDA but gsplat is not installed: pip install 'giga-orchestrate[cuda]'"
                ) from None
    if backend not in ("cpu", "gsplat"):
        raise ValueError(f"unknown renderer backend {backend!r} (auto, cpu, gsplat)")
    if backend not in _announced:
        _announced.add(backend)
        log.info("renderer backend: %s", backend)
    return backend


class NonFiniteError(ValueError):
    """A NaN or Inf reached the renderer (a training step that diverged)."""


def _check_finite(**tensors):
    for name, x in tensors.items():
        if not torch.isfinite(x).all():
            bad = (~torch.isfinite(x)).sum().item()
            raise NonFiniteError(f"rasterize: {name} has {bad} NaN/Inf value(s)")


def plane_depth(Nmap: Tensor, Dmap: Tensor, K: Tensor, width: int, height: int, ortho: bool = False) -> Tensor:
    """[H,W,1] depth where each pixel's ray meets the plane N . x + D = 0 (`Nmap` [H,W,3], `Dmap`
    [H,W,1], camera frame): camera z for a pinhole, 0 where the plane is edge-on or faces away."""
    dt, dev = Dmap.dtype, Dmap.device
    u = (torch.arange(width, dtype=dt, device=dev) + 0.5 - K[0, 2]) / K[0, 0]
    v = (torch.arange(height, dtype=dt, device=dev) + 0.5 - K[1, 2]) / K[1, 1]
    uu, vv = u[None, :].expand(height, width), v[:, None].expand(height, width)
    if ortho:  # the ray (x, y, t): N . (x, y, t) = -D  ->  t = (D + Nx x + Ny y) / -Nz
        num = Dmap + (Nmap[..., :2] * torch.stack([uu, vv], -1)).sum(-1, keepdim=True)
        denom = -Nmap[..., 2:3]
    else:  # the ray t (u, v, 1): t = D / -(N . r)
        r = torch.stack([uu, vv, torch.ones(height, width, dtype=dt, device=dev)], -1)
        num, denom = Dmap, -(Nmap * r).sum(-1, keepdim=True)
    ok = denom > 1e-6
    return torch.where(ok, num / torch.where(ok, denom, torch.ones_like(denom)), torch.zeros_like(Dmap))


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    features: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    *,
    backend: str = "auto",
    background: Optional[Tensor] = None,
    near: float = 0.01,
    far: float = 1e10,
    planar: bool = True,
    threads: Optional[int] = None,
    ortho: bool = False,
    median: bool = False,
) -> RenderOutput:
    """Render N Gaussians (means [N,3], quats [N,4] wxyz, scales [N,3], opacities [N],
    features [N,C]) with a world-to-camera `viewmat` [4,4] and intrinsics `K` [3,3]. `ortho`: an
    orthographic camera (pixel = K (x_cam, y_cam); the orthophoto and elevation model), whose
    planar depth is the camera z where the blended plane meets each pixel's ray. `median`: the
    depth is instead that of the plane of the Gaussian where each pixel's opacity crosses 0.5
    (no blend of the surface with what lies behind or before it; 0 where the pixel stays below
    0.5), forward only, by the native kernel on any device (the same frames wherever it runs)."""
    _check_finite(means=means, quats=quats, scales=scales, opacities=opacities, features=features, viewmat=viewmat, K=K)
    N, C = features.shape
    dev, dt = means.device, means.dtype
    be = select_backend(backend, dev)
    means2d, conics, depths, radii, pc, Rc = project(
        means, quats, scales, viewmat, K, width, height, near=near, far=far, ortho=ortho
    )
    if planar:
        idx = scales.detach().argmin(-1)
        n = Rc.gather(2, idx[:, None, None].expand(N, 3, 1))[..., 0]
        # facing the camera: against the ray (orthographic: the camera's z axis)
        facing = n[:, 2:3] if ortho else (n * pc).sum(-1, keepdim=True)
        flip = torch.where(facing > 0, -1.0, 1.0).to(dt)
        n = n * flip
        D = -(n * pc).sum(-1, keepdim=True)
        feats = torch.cat([features, n, D], -1)
    else:
        n = torch.zeros(N, 3, dtype=dt, device=dev)
        feats = features
    if N == 0:
        img = torch.zeros(height, width, feats.shape[1], dtype=dt, device=dev) + feats.sum() * 0
        alpha = torch.zeros(height, width, dtype=dt, device=dev)
    elif median and planar:
        nthreads = threads or torch.get_num_threads()
        with torch.no_grad():
            cpu = lambda x: x.detach().cpu()
            args = (cpu(means2d), cpu(conics), cpu(opacities), cpu(feats), cpu(radii), cpu(depths))
            img, alpha, _, med = _native_forward(*args, width, height, nthreads, median=True)
        img, alpha, med = img.to(dev), alpha.to(dev), med.to(dev)
    elif be == "cpu":
        nthreads = threads or torch.get_num_threads()
        img, alpha = _CompositeCPU.apply(means2d, conics, opacities, feats, radii, depths, width, height, nthreads)
    else:
        img, alpha = _composite_gsplat(means2d, conics, opacities, feats, radii, depths, width, height)
    alpha = alpha[..., None]
    color = img[..., :C]
    if background is not None:
        color = color + background * (1 - alpha)
    if planar:
        Nmap, Dmap = img[..., C : C + 3], img[..., C + 3 : C + 4]
        if median and N > 0:
            depth = plane_depth(med[..., C : C + 3], med[..., C + 3 : C + 4], K, width, height, ortho)
        else:
            depth = plane_depth(Nmap, Dmap, K, width, height, ortho)
    else:
        Nmap = torch.zeros(height, width, 3, dtype=dt, device=dev)
        Dmap = depth = torch.zeros(height, width, 1, dtype=dt, device=dev)
    return RenderOutput(color, alpha, Nmap, Dmap, depth, means2d, radii, n)
