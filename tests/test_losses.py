"""Every loss on constructed inputs with known answers."""

import math

import torch

from worker.losses import (
    depth_to_normal,
    flatten_loss,
    local_consistency_loss,
    ncc_errors,
    plane_homography,
    reprojection_errors,
    ssim,
)

K = torch.tensor([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]], dtype=torch.float64)
H, W = 60, 80


def plane_depth(n, d):
    """z-depth of the plane n.X = -d seen by a camera at the origin."""
    u = (torch.arange(W, dtype=torch.float64) + 0.5 - K[0, 2]) / K[0, 0]
    v = (torch.arange(H, dtype=torch.float64) + 0.5 - K[1, 2]) / K[1, 1]
    r = torch.stack([u[None].expand(H, W), v[:, None].expand(H, W), torch.ones(H, W, dtype=torch.float64)], -1)
    return (-d / (r @ n))[..., None]


def test_ssim_and_flatten():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(32, 32, 3, generator=g)
    assert abs(ssim(a, a).item() - 1) < 1e-6
    assert ssim(a, torch.rand(32, 32, 3, generator=g)).item() < 0.2
    s = torch.tensor([[1.0, 0.2, 3.0], [0.5, 0.5, 0.1]])
    assert abs(flatten_loss(s).item() - 0.15) < 1e-7


def test_depth_normal_of_planes():
    for n in (
        torch.tensor([0, 0, -1.0], dtype=torch.float64),
        torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64) / math.sqrt(1.13),
    ):
        d = plane_depth(n, 5.0)
        nd = depth_to_normal(d, K)
        inner = nd[1:-1, 1:-1]
        assert torch.allclose(inner, n.expand_as(inner), atol=1e-6)
        gt = torch.rand(H, W, 3, dtype=torch.float64)
        alpha = torch.ones(H, W, 1, dtype=torch.float64)
        normal = n.expand(H, W, 3).clone()
        assert local_consistency_loss(normal, d, K, gt, alpha).item() < 1e-6
        wrong = torch.tensor([0.5, 0, -0.8660254], dtype=torch.float64).expand(H, W, 3)
        assert local_consistency_loss(wrong, d, K, gt, alpha).item() > 0.05


def textured(Hh, Ww, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(Hh // 4 + 2, Ww // 4 + 2, generator=g, dtype=torch.float64)
    up = torch.nn.functional.interpolate(base[None, None], size=(Hh, Ww), mode="bicubic", align_corners=False)[0, 0]
    return up


def test_ncc_with_plane_homography():
    """A textured fronto-parallel plane at depth 5 seen by a reference and a shifted neighbour:
    warping by the true plane gives NCC ~ 1, a wrong depth gives much lower NCC."""
    n = torch.tensor([0, 0, -1.0], dtype=torch.float64)
    tex = textured(H * 2, W * 2)
    R = torch.eye(3, dtype=torch.float64)
    t = torch.tensor([-0.5, 0.2, 0.0], dtype=torch.float64)  # neighbour centre at (0.5, -0.2, 0)

    def image_of(cam_t):
        # plane z = 5 with texture in plane coordinates: pixel -> plane point -> texture lookup
        Hm = plane_homography(K, K, R, cam_t, n[None], torch.tensor([5.0], dtype=torch.float64))[0]
        ys, xs = torch.meshgrid(
            torch.arange(H, dtype=torch.float64) + 0.5, torch.arange(W, dtype=torch.float64) + 0.5, indexing="ij"
        )
        p = torch.stack([xs, ys, torch.ones_like(xs)], -1) @ torch.linalg.inv(Hm).T
        p = p[..., :2] / p[..., 2:]
        grid = torch.stack([p[..., 0] / (W * 2) * 2 - 1 + 0.25, p[..., 1] / (H * 2) * 2 - 1 + 0.25], -1)
        return torch.nn.functional.grid_sample(tex[None, None], grid[None], align_corners=False)[0, 0]

    ref = image_of(torch.zeros(3, dtype=torch.float64))
    nbr = image_of(t)
    pix = torch.stack(torch.meshgrid(torch.arange(15, 60, 5), torch.arange(12, 45, 5), indexing="xy"), -1).reshape(
        -1, 2
    )
    good = plane_homography(K, K, R, t, n.expand(len(pix), 3), torch.full((len(pix),), 5.0, dtype=torch.float64))
    bad = plane_homography(K, K, R, t, n.expand(len(pix), 3), torch.full((len(pix),), 2.5, dtype=torch.float64))
    e_good, in_g = ncc_errors(ref, nbr, pix, good)
    e_bad, in_b = ncc_errors(ref, nbr, pix, bad)
    assert in_g.float().mean() > 0.8
    assert e_good[in_g].mean() < 0.02  # NCC close to 1
    assert e_bad[in_b].mean() > 10 * e_good[in_g].mean()


def test_reprojection_error_zero_for_consistent_depths():
    n = torch.tensor([0.1, 0, -1.0], dtype=torch.float64)
    n = n / n.norm()
    d_ref = plane_depth(n, 5.0)
    R = torch.eye(3, dtype=torch.float64)
    t = torch.tensor([-0.4, 0.0, 0.0], dtype=torch.float64)
    # the neighbour sees the same plane: in its coordinates n.X' = -(d - n.t') with X' = X + t
    d_nbr = plane_depth(n, 5.0 - (n @ t).item())
    pix = torch.stack(torch.meshgrid(torch.arange(10, 70, 7), torch.arange(8, 50, 7), indexing="xy"), -1).reshape(-1, 2)
    err = reprojection_errors(d_ref, d_nbr, pix, K, K, R, t)
    assert err.max() < 1e-4
    err2 = reprojection_errors(d_ref, d_nbr * 1.1, pix, K, K, R, t)
    assert err2.median() > 0.3  # ~ 10% of the 4.8 px disparity


def test_weighted_geo_discounts_occlusion_and_has_the_right_gradient():
    from worker.losses import weighted_geo

    err = torch.full((100,), 0.2, dtype=torch.float64)
    ok = torch.ones(100, dtype=torch.bool)
    assert torch.isclose(weighted_geo(err, ok), torch.tensor(0.2, dtype=torch.float64))  # constant: the mean
    err2 = err.clone()
    err2[:10] = 0.9  # 10 % occluded pixels
    plain = torch.where(ok, err2, 0.0).sum() / 100
    w = weighted_geo(err2, ok)
    assert 0.2 < w < plain  # pulled towards the consistent pixels
    ok2 = ok.clone()
    ok2[:10] = False
    assert torch.isclose(weighted_geo(err2, ok2), torch.tensor(0.2, dtype=torch.float64))
    assert weighted_geo(err2, torch.zeros_like(ok)) == 0  # nothing kept: 0, not NaN
    x = (torch.rand(50, dtype=torch.float64) * 0.9).requires_grad_()
    keep = torch.rand(50) > 0.3
    # the weights are constants: d/dx sum(w x) / sum(w) = w / sum(w)
    weighted_geo(x, keep).backward()
    wt = torch.where(keep, torch.exp(-x.detach()), torch.zeros(()).double())
    assert torch.allclose(x.grad, wt / wt.sum())


def test_normal_prior_loss_is_zero_on_the_surface_and_turns_a_disc_towards_it():
    from worker.losses import gaussian_normals, normal_prior_loss

    prior = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)  # a wall; no prior
    scales = torch.tensor([[1.0, 1.0, 0.01], [1.0, 1.0, 0.01]], dtype=torch.float64)  # flat along local z
    s = math.sqrt(0.5)
    wall = torch.tensor([[s, s, 0, 0], [1.0, 0, 0, 0]], dtype=torch.float64)  # x by 90 deg: z -> -y
    assert torch.allclose(gaussian_normals(wall, scales)[0].abs(), prior[0])
    assert normal_prior_loss(wall, scales, prior).abs() < 1e-12
    flat = torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]], dtype=torch.float64)  # lying horizontal
    assert torch.isclose(normal_prior_loss(flat, scales, prior), torch.tensor(1.0, dtype=torch.float64))
    q = torch.tensor([[0.9, 0.3, 0.1, 0.05], [0.7, 0.1, 0.2, 0.3]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: normal_prior_loss(x, scales, prior), (q,))
    # a few gradient steps turn the horizontal disc towards the wall; the one without a prior stays
    q = flat.clone().requires_grad_()
    q.data[0] = torch.tensor([0.99, 0.1, 0.0, 0.0], dtype=torch.float64)
    before = normal_prior_loss(q, scales, prior).item()
    for _ in range(50):
        q.grad = None
        normal_prior_loss(q, scales, prior).backward()
        q.data -= 0.2 * q.grad
    assert normal_prior_loss(q, scales, prior).item() < 0.1 * before
    assert torch.equal(q.data[1], flat[1])


def test_needle_loss_spares_discs_and_shortens_needles():
    from worker.losses import needle_loss

    s = torch.tensor(
        [
            [1.0, 1.0, 1e-4],  # a flat disc: free, however thin
            [2.0, 1.0, 1.0],  # within the ratio: free
            [12.0, 1.0, 1e-4],
        ],  # a needle 12x longer than wide: log(12 / 3) over
        dtype=torch.float64,
    )
    assert torch.isclose(needle_loss(s, 3.0), torch.tensor(math.log(4.0) / 3, dtype=torch.float64))
    x = torch.tensor([[5.0, 0.7, 0.01], [0.3, 4.0, 0.2]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: needle_loss(t, 3.0), (x,))
    needle_loss(x, 3.0).backward()
    assert x.grad[0, 0] > 0 and x.grad[0, 1] < 0 and x.grad[0, 2] == 0  # shorter, wider, thickness free
