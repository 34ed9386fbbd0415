"""Real spherical harmonics in the convention of 3D Gaussian Splatting (the reference CUDA
renderer, gsplat, and the viewers that read its PLY): colour = max(0, sum_k c_k Y_k(d) + 0.5),
d the unit direction from the camera to the Gaussian. `tests/test_export.py` checks the basis
against gsplat's own PyTorch implementation (signs and order matter: a viewer reads them)."""

from __future__ import annotations

import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def n_coeffs(degree: int) -> int:
    return (degree + 1) ** 2


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """[..., 3] directions (need not be unit) -> [..., (degree+1)^2] basis values."""
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [C2[0] * xy, C2[1] * yz, C2[2] * (2 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            C3[0] * y * (3 * xx - yy),
            C3[1] * xy * z,
            C3[2] * y * (4 * zz - xx - yy),
            C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            C3[4] * x * (4 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, -1)


def eval_sh(coeffs: Tensor, dirs: Tensor) -> Tensor:
    """coeffs [N, B, 3], dirs [N, 3] -> RGB [N, 3] as a 3DGS renderer shows it (offset 0.5, >= 0)."""
    deg = int(round(coeffs.shape[1] ** 0.5)) - 1
    return ((sh_basis(dirs, deg)[..., None] * coeffs).sum(-2) + 0.5).clamp_min(0.0)
