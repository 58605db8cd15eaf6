"""The CPU Gaussian rasterizer: tiled fast path == dense reference (values and gradients), float64
gradcheck on a tiny case, projection against a direct Monte-Carlo of the 3D Gaussian."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mace_engine.render import Gaussians, render
from mace_engine.render.composite import ALPHA_MAX, T_MIN, composite
from mace_engine.render.projection import LOW_PASS_PX2, covariance_3d, project


def scene(n=200, seed=0, dtype=torch.float64, degree=1):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([1.2, 1.0, 0.5], dtype=dtype) + torch.tensor([0, 0, 6.0], dtype=dtype)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.25 + 0.05
    opac = torch.rand(n, generator=g, dtype=dtype) * 0.8 + 0.1
    sh = torch.randn(n, (degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.4
    return Gaussians(means, quats, scales, opac, sh)


def camera(W=48, H=40, dtype=torch.float64):
    K = torch.tensor([[50.0, 0, (W - 1) / 2 + 1.3], [0, 52.0, (H - 1) / 2 - 0.7], [0, 0, 1]], dtype=dtype)
    c2w = torch.eye(4, dtype=dtype)
    c2w[:3, 3] = torch.tensor([0.1, -0.2, 0.3])
    return c2w, K, W, H


@pytest.mark.parametrize("tile", [8, 16])
def test_tiled_matches_dense_values_and_gradients(tile):
    g = scene()
    params = [g.means_N3, g.quats_N4, g.scales_N3, g.opacities_N, g.sh_NK3]
    for p in params:
        p.requires_grad_(True)
    c2w, K, W, H = camera()
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=torch.float64)
    weights = torch.randn(H, W, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    outs = []
    for dense in (False, True):
        o = render(g, c2w, K, W, H, background_3=bg, tile=tile, dense=dense)
        grads = torch.autograd.grad((o.image_HW3 * weights).sum() + o.alpha_HW.sum(), params)
        outs.append((o, grads))
    (a, ga), (b, gb) = outs
    assert a.n_visible > 100
    assert (a.alpha_HW > 0.5).float().mean() > 0.3  # a real, overlapping scene
    torch.testing.assert_close(a.image_HW3, b.image_HW3, atol=1e-12, rtol=0)
    torch.testing.assert_close(a.alpha_HW, b.alpha_HW, atol=1e-12, rtol=0)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-9)


def test_gradcheck_float64():
    g = scene(n=6, seed=1, degree=0)
    c2w, K, W, H = camera(W=12, H=10)
    g.means_N3 = g.means_N3 * torch.tensor([0.15, 0.15, 1.0], dtype=torch.float64)  # all on screen
    g.scales_N3 = g.scales_N3 + 0.1
    g.opacities_N = g.opacities_N.clamp(0.2, 0.8)

    def f(means, scales, opac, sh):
        o = render(Gaussians(means, g.quats_N4, scales, opac, sh), c2w, K, W, H)
        return o.image_HW3, o.alpha_HW

    inputs = [t.clone().requires_grad_(True) for t in (g.means_N3, g.scales_N3, g.opacities_N, g.sh_NK3)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_projection_matches_monte_carlo_covariance():
    """The 2D covariance is the Jacobian-linearised projection of the 3D one (+ low-pass)."""
    torch.manual_seed(0)
    mean = torch.tensor([[0.3, -0.2, 5.0]], dtype=torch.float64)
    q = torch.tensor([[0.9, 0.2, -0.3, 0.1]], dtype=torch.float64)
    s = torch.tensor([[0.02, 0.01, 0.03]], dtype=torch.float64)
    K = torch.tensor([[400.0, 0, 160], [0, 410.0, 120], [0, 0, 1]], dtype=torch.float64)
    p = project(mean, q, s, torch.eye(4, dtype=torch.float64), K, 320, 240)
    Sigma = covariance_3d(q, s)[0]
    X = torch.distributions.MultivariateNormal(mean[0], Sigma).sample((200_000,))
    uv = (X @ K.T)[:, :2] / X[:, 2:3]
    cov_mc = torch.cov(uv.T) + LOW_PASS_PX2 * torch.eye(2, dtype=torch.float64)
    a, b, c = p.conics_N3[0]
    cov = torch.linalg.inv(torch.tensor([[a, b], [b, c]]))
    torch.testing.assert_close(cov, cov_mc, rtol=0.02, atol=0.02)
    torch.testing.assert_close(p.means2d_N2[0], torch.tensor([0.3 / 5 * 400 + 160, -0.2 / 5 * 410 + 120], dtype=torch.float64))
    assert p.radii_N[0] == math.ceil(3 * math.sqrt(torch.linalg.eigvalsh(cov).max()))


def test_compositing_thresholds():
    """alpha capped at 0.99; a pixel stops before the splat that would take transmittance below 1e-4."""
    pix = torch.zeros(1, 1, 2, dtype=torch.float64)
    n = 3
    means = torch.zeros(1, n, 2, dtype=torch.float64)
    conics = torch.tensor([[[1.0, 0, 1.0]] * n], dtype=torch.float64)
    opac = torch.ones(1, n, dtype=torch.float64)
    colors = torch.eye(3, dtype=torch.float64)[None]
    col, T = composite(pix, means, conics, opac, colors, torch.ones(1, n, dtype=torch.bool))
    # splat 1: alpha 0.99 -> T 0.01; splat 2: T would be 1e-4 (kept, == T_MIN); splat 3: 1e-6 < T_MIN (dropped)
    np.testing.assert_allclose(col[0, 0].numpy(), [ALPHA_MAX, ALPHA_MAX * (1 - ALPHA_MAX), 0.0], atol=1e-15)
    assert T[0, 0].item() == pytest.approx((1 - ALPHA_MAX) ** 2) and T[0, 0] >= T_MIN * 0.999


def test_splat_lands_on_its_pixel_and_behind_camera_is_culled():
    g = Gaussians(torch.tensor([[0.0, 0.0, 4.0], [0.0, 0.0, -4.0]], dtype=torch.float64),
                  torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=torch.float64), torch.full((2, 3), 0.01, dtype=torch.float64),
                  torch.tensor([0.9, 0.9], dtype=torch.float64), torch.zeros(2, 1, 3, dtype=torch.float64))
    K = torch.tensor([[30.0, 0, 10.0], [0, 30.0, 7.0], [0, 0, 1]], dtype=torch.float64)
    o = render(g, torch.eye(4, dtype=torch.float64), K, 21, 15)
    assert o.n_visible == 1
    v, u = np.unravel_index(int(o.alpha_HW.argmax()), o.alpha_HW.shape)
    assert (u, v) == (10, 7) and o.alpha_HW.max().item() == pytest.approx(0.9 * 1.0, abs=1e-9)
    assert o.depth_HW[7, 10].item() == pytest.approx(0.9 * 4.0)
