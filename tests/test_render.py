"""The CPU renderer against gsplat's PyTorch reference, finite differences, planar depth, edge cases."""

import math

import pytest
import torch

from worker.render import rasterize
from worker.render.rasterize import _CompositeCPU, project
from worker.render.reference import reference_composite, reference_project


def random_scene(N, seed=0, dtype=torch.float64, zlo=2.0, zhi=8.0, logscale=math.log(0.08), spread=1.0):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(N, 3, generator=g, dtype=dtype) * torch.tensor(
        [2.4, 1.8, zhi - zlo], dtype=dtype
    ) - torch.tensor([1.2, 0.9, -zlo], dtype=dtype)
    means[:, :2] *= spread
    quats = torch.randn(N, 4, generator=g, dtype=dtype)
    scales = torch.exp(torch.randn(N, 3, generator=g, dtype=dtype) * 0.3 + logscale)
    opac = torch.sigmoid(torch.randn(N, generator=g, dtype=dtype))
    feats = torch.rand(N, 5, generator=g, dtype=dtype)
    return means, quats, scales, opac, feats


def cam(W=64, H=48, f=60.0, dtype=torch.float64):
    return torch.eye(4, dtype=dtype), torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=dtype)


def rel(a, b):
    return ((a - b).norm() / b.norm().clamp_min(1e-30)).item()


def test_projection_matches_gsplat():
    means, quats, scales, opac, feats = random_scene(300, spread=1.6)
    V, K = cam()
    m2, cn, d, r, _, _ = project(means, quats, scales, V, K, 64, 48)
    rr, rm2, rd, rcn = reference_project(means, quats, scales, V, K, 64, 48)
    assert torch.equal(r, rr.int())
    vis = (r > 0).all(-1)
    assert vis.sum() > 100 and (~vis).sum() > 0  # both cases are exercised
    assert rel(m2[vis], rm2[vis]) < 1e-10 and rel(cn[vis], rcn[vis]) < 1e-10 and rel(d, rd) < 1e-12


@pytest.mark.parametrize("dtype,tol_img,tol_grad", [(torch.float64, 1e-10, 1e-8), (torch.float32, 1e-4, 1e-3)])
def test_cpu_matches_reference_image_and_gradients(dtype, tol_img, tol_grad):
    W, H = 64, 48
    means, quats, scales, opac, feats = random_scene(250, seed=1, dtype=dtype, spread=1.5)
    V, K = cam(W, H, dtype=dtype)
    target = torch.rand(H, W, 5, dtype=dtype, generator=torch.Generator().manual_seed(9))

    def run(composite):
        leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, feats)]
        m, q, s, o, f = leaves
        m2, cn, d, r, _, _ = project(m, q, s, V, K, W, H)
        img, a = composite(m2, cn, o, f, r, d)
        loss = (img - target).abs().sum() + 0.3 * a.sum()
        loss.backward()
        return img, a.reshape(H, W, 1), [x.grad for x in leaves]

    img, a, grads = run(lambda m2, cn, o, f, r, d: _CompositeCPU.apply(m2, cn, o, f, r, d, W, H, 2))
    rimg, ra, rgrads = run(lambda m2, cn, o, f, r, d: reference_composite(m2, cn, o, f, r, d, W, H))
    assert a.max() > 0.9 and a.min() < 0.5  # a scene with overlap and empty pixels
    assert rel(img, rimg) < tol_img and rel(a, ra) < tol_img
    for name, g, rg in zip(["means", "quats", "scales", "opacities", "features"], grads, rgrads):
        assert rel(g, rg) < tol_grad, name


def test_early_termination_matches_reference():
    """Many opaque layers: the T <= 1e-4 stop is hit and must agree."""
    W, H = 32, 32
    N = 60
    means = torch.zeros(N, 3, dtype=torch.float64)
    means[:, 2] = torch.linspace(2, 4, N)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(N, 1)
    scales = torch.full((N, 3), 0.6, dtype=torch.float64)
    opac = torch.full((N,), 0.95, dtype=torch.float64)
    feats = torch.rand(N, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    V, K = cam(W, H, f=30.0)
    m2, cn, d, r, _, _ = project(means, quats, scales, V, K, W, H)
    img, a = _CompositeCPU.apply(m2, cn, opac, feats, r, d, W, H, 1)
    rimg, ra = reference_composite(m2, cn, opac, feats, r, d, W, H)
    assert rel(img, rimg) < 1e-10 and (1 - a[16, 16]) < 1e-3


def test_finite_difference_gradients_float64():
    W, H = 20, 16
    means, quats, scales, opac, feats = random_scene(12, seed=4, logscale=math.log(0.2), spread=0.5)
    V, K = cam(W, H, f=20.0)
    tgt = torch.rand(H, W, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def f(m, q, s, o, c):
        out = rasterize(m, q, s, o, c, V, K, W, H, planar=True)
        return ((out.image - tgt) ** 2).sum() + out.alpha.sum() + (out.plane_dist**2).sum() * 0.1

    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, feats)]
    assert torch.autograd.gradcheck(f, leaves, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_threads_do_not_change_results():
    means, quats, scales, opac, feats = random_scene(400, seed=5, dtype=torch.float32)
    V, K = cam(96, 64, dtype=torch.float32)
    outs = []
    for th in (1, 2):
        leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, feats)]
        o = rasterize(*leaves, V, K, 96, 64, threads=th)
        o.image.sum().backward()
        outs.append((o.image.detach(), leaves[0].grad))
    assert torch.equal(outs[0][0], outs[1][0])
    assert rel(outs[0][1], outs[1][1]) < 1e-5


def test_planar_depth_of_tilted_plane():
    """Flat Gaussians on the plane z = 5 + 0.3 x: the unbiased depth recovers the plane."""
    W, H = 48, 40
    g = torch.Generator().manual_seed(2)
    xy = torch.rand(3000, 2, generator=g, dtype=torch.float64) * torch.tensor([4.0, 3.4]) - torch.tensor([2.0, 1.7])
    z = 5 + 0.3 * xy[:, 0]
    means = torch.cat([xy, z[:, None]], 1)
    n = torch.tensor([-0.3, 0.0, 1.0], dtype=torch.float64)
    n = n / n.norm()
    # rotation taking z to n: about y by atan(0.3)... build quaternion from axis-angle
    ang = math.atan(0.3)
    q = torch.tensor([math.cos(-ang / 2), 0, math.sin(-ang / 2), 0], dtype=torch.float64).repeat(3000, 1)
    scales = torch.tensor([0.12, 0.12, 1e-4], dtype=torch.float64).repeat(3000, 1)
    opac = torch.full((3000,), 0.8, dtype=torch.float64)
    V, K = cam(W, H, f=40.0)
    out = rasterize(means, q, scales, opac, torch.ones(3000, 1, dtype=torch.float64), V, K, W, H)
    u = (torch.arange(W, dtype=torch.float64) + 0.5 - W / 2) / 40.0
    true = 5 / (1 - 0.3 * u)[None, :].expand(H, W)  # z = 5 + 0.3 x, x = u z
    m = out.alpha[..., 0] > 0.9
    assert m.float().mean() > 0.5
    err = (out.depth[..., 0] - true).abs()[m]
    assert err.max() < 1e-6
    nrm = out.normal / out.normal.norm(dim=-1, keepdim=True)
    assert torch.allclose(nrm[m], -n.expand(int(m.sum()), 3), atol=1e-6)  # faces the camera


def test_median_depth_is_the_plane_where_the_opacity_crosses_one_half():
    """`median=True`: per pixel, the plane depth of the Gaussian (in depth order, after the
    kernel's skips) at which the transmittance first drops to 0.5, against a dense reference
    built on `reference_composite`'s rules; 0 where the pixel stays below 0.5. Two layers, a
    near half-transparent one above an opaque one: the blended depth lies between them, the median
    on the one that makes the pixel opaque."""
    W, H = 40, 32
    means, quats, scales, opac, feats = random_scene(300, seed=7, spread=1.4)
    V, K = cam(W, H, f=36.0)
    med = rasterize(means, quats, scales, opac, feats, V, K, W, H, median=True)
    blend = rasterize(means, quats, scales, opac, feats, V, K, W, H)
    assert torch.equal(med.image, blend.image) and torch.equal(med.alpha, blend.alpha)
    # the reference: each Gaussian's plane (normal n, offset D) and the dense per-pixel weights
    from worker.render.rasterize import plane_depth

    m2, cn, d, r, pc, _ = project(means, quats, scales, V, K, W, H)
    nD = torch.cat([med.gaussian_normals, -(med.gaussian_normals * pc).sum(-1, keepdim=True)], -1)
    order = torch.argsort(d, stable=True)
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    px, py = xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5
    mm, c, o = m2[order], cn[order], opac[order]
    tile = 16
    tmin = torch.floor(mm / tile - r[order] / tile).int()
    tmax = torch.ceil(mm / tile + r[order] / tile).int()
    member = (
        ((xs.reshape(-1) // tile)[:, None] >= tmin[None, :, 0]) & ((xs.reshape(-1) // tile)[:, None] < tmax[None, :, 0])
        & ((ys.reshape(-1) // tile)[:, None] >= tmin[None, :, 1]) & ((ys.reshape(-1) // tile)[:, None] < tmax[None, :, 1])
        & (r[order] > 0).all(-1)[None]
    )  # fmt: skip
    dx, dy = mm[None, :, 0] - px[:, None], mm[None, :, 1] - py[:, None]
    sigma = 0.5 * (c[None, :, 0] * dx**2 + c[None, :, 2] * dy**2) + c[None, :, 1] * dx * dy
    alpha = torch.clamp_max(o[None] * torch.exp(-sigma), 0.999)
    alpha = torch.where(member & (sigma >= 0) & (alpha >= 1 / 255), alpha, torch.zeros_like(alpha))
    T_after = torch.cumprod(1 - alpha, 1)  # (the T <= 1e-4 stop comes long after 0.5)
    crossed = T_after <= 0.5
    first = crossed.float().argmax(1)
    has = crossed.any(1)
    planes = nD[order][first]  # [P, 4]
    ref = plane_depth(planes[:, :3].reshape(H, W, 3), planes[:, 3:].reshape(H, W, 1), K, W, H)[..., 0]
    ref = torch.where(has.reshape(H, W), ref, torch.zeros_like(ref))
    assert has.float().mean() > 0.3 and (~has).any()  # both kinds of pixel
    assert torch.allclose(med.depth[..., 0], ref, atol=1e-9)
    assert ((med.depth[..., 0] - blend.depth[..., 0]).abs() > 1e-3).any()  # not the blended depth
    # two fronto-parallel layers: 0.4 opaque at z = 4 over opaque at z = 6
    q = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(2, 1)
    s2 = torch.tensor([[3.0, 3.0, 1e-4]], dtype=torch.float64).repeat(2, 1)
    mu = torch.tensor([[0.0, 0, 4.0], [0.0, 0, 6.0]], dtype=torch.float64)
    args = (
        mu,
        q,
        s2,
        torch.tensor([0.4, 0.99], dtype=torch.float64),
        torch.ones(2, 1, dtype=torch.float64),
        V,
        K,
        W,
        H,
    )
    two_med, two_blend = rasterize(*args, median=True), rasterize(*args)
    centre = (H // 2, W // 2, 0)
    assert abs(two_med.depth[centre].item() - 6.0) < 1e-6
    assert 4.5 < two_blend.depth[centre].item() < 5.9


def test_edge_cases():
    V, K = cam(32, 24, dtype=torch.float32)
    empty = rasterize(
        torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3), V, K, 32, 24
    )
    assert empty.image.shape == (24, 32, 3) and empty.alpha.abs().sum() == 0
    means, quats, scales, opac, feats = random_scene(50, dtype=torch.float32)
    behind = rasterize(means * torch.tensor([1, 1, -1.0]), quats, scales, opac, feats, V, K, 32, 24)
    assert behind.alpha.abs().sum() == 0 and not behind.visible.any()
    for s in (1e-7, 1e3):
        o = rasterize(means, quats, torch.full_like(scales, s), opac, feats, V, K, 32, 24)
        assert torch.isfinite(o.image).all() and torch.isfinite(o.depth).all()
    bad = means.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="means"):
        rasterize(bad, quats, scales, opac, feats, V, K, 32, 24)
    badf = feats.clone()
    badf[0, 0] = float("inf")
    with pytest.raises(ValueError, match="features"):
        rasterize(means, quats, scales, opac, badf, V, K, 32, 24)


def test_border_straddling_gaussians_match_reference():
    W, H = 40, 30
    means, quats, scales, opac, feats = random_scene(200, seed=7, spread=2.5, logscale=math.log(0.15))
    V, K = cam(W, H, f=40.0)
    m2, cn, d, r, _, _ = project(means, quats, scales, V, K, W, H)
    straddle = ((m2[:, 0] - r[:, 0] < 0) | (m2[:, 0] + r[:, 0] > W)) & (r > 0).all(-1)
    assert straddle.sum() > 10
    img, a = _CompositeCPU.apply(m2, cn, opac, feats, r, d, W, H, 2)
    rimg, ra = reference_composite(m2, cn, opac, feats, r, d, W, H)
    assert rel(img, rimg) < 1e-10


@pytest.mark.cuda
@pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device: the gsplat backend is checked by bench/gpu_check.sh"
)
def test_gsplat_backend_matches_cpu():
    """Native CPU kernel and gsplat on identical inputs: colour, alpha, the planar channels,
    unbiased depth, and every input gradient incl. the 2D-mean gradient densification reads."""
    means, quats, scales, opac, feats = random_scene(2000, seed=8, dtype=torch.float32)
    V, K = cam(128, 96, f=120.0, dtype=torch.float32)
    g = torch.Generator().manual_seed(3)
    w_img, w_n, w_d, w_dep = (torch.rand(96, 128, c, generator=g) for c in (5, 3, 1, 1))

    def run(dev, backend):
        leaves = [x.to(dev).clone().requires_grad_(True) for x in (means, quats, scales, opac, feats)]
        o = rasterize(*leaves, V.to(dev), K.to(dev), 128, 96, backend=backend)
        o.means2d.retain_grad()
        loss = (
            (o.image * w_img.to(dev)).sum()
            + (o.normal * w_n.to(dev)).sum()
            + (o.plane_dist * w_d.to(dev)).sum()
            + (o.depth * w_dep.to(dev)).sum()
            + o.alpha.sum()
        )
        loss.backward()
        return o, [x.grad.cpu() for x in leaves] + [o.means2d.grad.cpu()]

    cpu, gc = run(torch.device("cpu"), "cpu")
    gpu, gg = run(torch.device("cuda"), "auto")  # auto picks gsplat for CUDA tensors
    for k in ("image", "alpha", "normal", "plane_dist", "depth"):
        assert rel(getattr(gpu, k).detach().cpu(), getattr(cpu, k).detach()) < 1e-3, k
    assert torch.equal(gpu.radii.cpu(), cpu.radii)
    for name, a, b in zip(("means", "quats", "scales", "opacities", "features", "means2d"), gg, gc):
        assert rel(a, b) < 1e-2, name
