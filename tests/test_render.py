"""The CPU Gaussian rasterizer: tiled fast path == dense reference (values and gradients), float64
gradcheck on a tiny case, projection against a direct Monte-Carlo of the 3D Gaussian."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mace_engine.render import Gaussians, render
from mace_engine.render.composite import ALPHA_MAX, T_MIN, composite, fused_composite
from mace_engine.render.projection import LOW_PASS_PX2, covariance_3d, project
from mace_engine.render import rasterize as rasterize_module
from mace_engine.render.rasterize import bin_tiles, contributing, ellipse_box_min, tile_pixels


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


@pytest.mark.parametrize("tile,opaque", [(8, False), (16, False), (4, True)])
def test_tiled_matches_dense_values_and_gradients(tile, opaque, monkeypatch):
    """``opaque``: opacities 0.95-1, so alphas hit the 0.99 cap and pixels stop at T_MIN, and pairs are
    pruned before the backward however short the lists (the threshold is set to 0)."""
    g = scene()
    if opaque:
        monkeypatch.setattr(rasterize_module, "PRUNE_MIN_LIST", 0)
        g.opacities_N = 0.95 + 0.05 * torch.rand(len(g.opacities_N), generator=torch.Generator().manual_seed(5),
                                                 dtype=torch.float64)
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


def test_fused_composite_matches_autograd():
    """The hand-written backward against autograd through the same forward, on padded groups with capped
    alphas and pixels that reach T_MIN."""
    gen = torch.Generator().manual_seed(7)
    B, P, G = 3, 5, 40
    pix = torch.rand(B, P, 2, generator=gen, dtype=torch.float64) * 4
    means = torch.rand(B, G, 2, generator=gen, dtype=torch.float64) * 4
    conics = torch.stack([torch.rand(B, G, generator=gen, dtype=torch.float64) + 0.3,
                          0.2 * torch.rand(B, G, generator=gen, dtype=torch.float64) - 0.1,
                          torch.rand(B, G, generator=gen, dtype=torch.float64) + 0.3], -1)
    opac = torch.rand(B, G, generator=gen, dtype=torch.float64) * 0.3 + 0.7
    opac[:, :3] = 1.0  # capped at 0.99 where the Gaussian peaks
    colors = torch.rand(B, G, 3, generator=gen, dtype=torch.float64)
    present = torch.arange(G)[None, :] < torch.tensor([[G], [G - 7], [12]])
    inputs = [t.clone().requires_grad_(True) for t in (means, conics, opac, colors)]
    wc = torch.randn(B, P, 3, generator=gen, dtype=torch.float64)
    wT = torch.randn(B, P, generator=gen, dtype=torch.float64)
    results = []
    for fn in (composite, fused_composite):
        col, T = fn(pix, *inputs[:3], inputs[3], present)
        results.append((col, T, torch.autograd.grad((col * wc).sum() + (T * wT).sum(), inputs)))
    (ca, Ta, ga), (cb, Tb, gb) = results
    assert (Ta < 10 * T_MIN).any()  # some pixels ran out of transmittance
    torch.testing.assert_close(cb, ca, atol=1e-14, rtol=0)
    torch.testing.assert_close(Tb, Ta, atol=1e-14, rtol=0)
    for x, y in zip(gb, ga):
        torch.testing.assert_close(x, y, atol=1e-11, rtol=1e-9)
    assert all(float(x.abs().sum()) > 0 for x in gb)


def test_binning_drops_pairs_that_draw_nothing():
    """The ellipse-box test and the pruning pass shrink the lists; every pair they drop draws nothing."""
    g = scene(n=400)
    g.opacities_N = g.opacities_N * 0 + 0.98
    c2w, K, W, H = camera(W=64, H=48)
    w2c = torch.linalg.inv(c2w)
    p = project(g.means_N3, g.quats_N4, g.scales_N3, w2c, K, W, H)
    square = bin_tiles(p.means2d_N2, p.radii_N, p.depths_N, p.valid_N, H, W, 4)
    ellipse = bin_tiles(p.means2d_N2, p.radii_N, p.depths_N, p.valid_N, H, W, 4, p.conics_N3, g.opacities_N)
    pix = tile_pixels(H, W, 4, torch.float64)
    drawn = contributing(*square, pix, p.means2d_N2, p.conics_N3, g.opacities_N, 8_000_000)
    assert len(drawn[0]) < len(ellipse[0]) < len(square[0])
    # the pairs drawn are the same whichever list the pruning starts from, in the same order
    for x, y in zip(drawn, contributing(*ellipse, pix, p.means2d_N2, p.conics_N3, g.opacities_N, 8_000_000)):
        assert torch.equal(x, y)


def test_ellipse_box_min_is_the_least_over_the_box():
    gen = torch.Generator().manual_seed(2)
    n = 500
    lo = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 12 - 8
    size = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 4
    L = torch.randn(n, 2, 2, generator=gen, dtype=torch.float64)
    conic = L @ L.transpose(1, 2) + 0.05 * torch.eye(2, dtype=torch.float64)
    conics = torch.stack([conic[:, 0, 0], conic[:, 0, 1], conic[:, 1, 1]], -1)
    got = ellipse_box_min(lo[:, 0], lo[:, 0] + size[:, 0], lo[:, 1], lo[:, 1] + size[:, 1], conics)
    s = torch.linspace(0, 1, 201, dtype=torch.float64)
    dx = lo[:, 0, None, None] + size[:, 0, None, None] * s[None, :, None]
    dy = lo[:, 1, None, None] + size[:, 1, None, None] * s[None, None, :]
    a, b, c = (conics[:, i, None, None] for i in range(3))
    brute = (a * dx * dx + 2 * b * dx * dy + c * dy * dy).flatten(1).min(1).values
    assert (got <= brute + 1e-12).all()  # never above the least (so the binning never drops a drawn pair)
    torch.testing.assert_close(got, brute, atol=0.05, rtol=0.01)  # and as tight as the sampling can tell
    assert (got == 0).any() and (got > 1).any()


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


def wide_scene(n=3000, seed=0, dtype=torch.float64):
    """Gaussians all around the camera of ``camera()`` (behind it, beside it, at the near plane), a tenth of them
    big (up to 1.5 m): most cannot reach the image, some reach it from outside it."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * torch.tensor([24.0, 20.0, 20.0], dtype=dtype)
    means[:, 2] += 4.0
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.3 + 0.02
    scales[::10] *= 5.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    opac = torch.rand(n, generator=g, dtype=dtype) * 0.8 + 0.1
    return Gaussians(means, quats, scales, opac, torch.randn(n, 4, 3, generator=g, dtype=dtype) * 0.4)


def test_the_view_cull_keeps_every_gaussian_project_draws():
    from mace_engine.render.projection import could_be_visible

    c2w, K, W, H = camera()
    w2c = torch.linalg.inv(c2w)
    for seed in range(5):
        g = wide_scene(seed=seed)
        valid = project(g.means_N3, g.quats_N4, g.scales_N3, w2c, K, W, H).valid_N
        keep = could_be_visible(g.means_N3, g.scales_N3, w2c, K, W, H)
        assert valid.sum() > 50 and not (valid & ~keep).any()
        assert keep.float().mean() < 0.5  # and it drops most of what cannot be seen
        # how loose it is: kept but not drawn, within a few times what is drawn
        assert (keep & ~valid).sum() < 3 * valid.sum()


def test_the_compiled_view_cull_is_the_torch_mask(native_built):
    """``could_be_visible(compiled=True)`` gives the torch code's mask, Gaussian for Gaussian, around a rotated
    camera, in float64 and float32 (so it still holds every Gaussian the compiled projection draws)."""
    from mace_engine.render.projection import could_be_visible

    c2w, K, W, H = camera()
    c2w[:3, :3] = torch.linalg.matrix_exp(torch.tensor([[0, -0.2, 0.1], [0.2, 0, -0.1], [-0.1, 0.1, 0]],
                                                       dtype=torch.float64))
    for dtype in (torch.float64, torch.float32):
        w2c, K_ = torch.linalg.inv(c2w).to(dtype), K.to(dtype)
        for seed in range(3):
            g = wide_scene(n=20000, seed=seed, dtype=dtype)
            keep = could_be_visible(g.means_N3, g.scales_N3, w2c, K_, W, H, compiled=True)
            assert torch.equal(keep, could_be_visible(g.means_N3, g.scales_N3, w2c, K_, W, H))
            valid = project(g.means_N3, g.quats_N4, g.scales_N3, w2c, K_, W, H, compiled=True).valid_N
            assert valid.sum() > 300 and not (valid & ~keep).any() and keep.float().mean() < 0.5


@pytest.mark.parametrize("compiled", [False, True])
def test_a_culled_render_draws_what_the_whole_set_draws(compiled, request):
    """The fast path renders only the Gaussians that could reach the view: the same image, alpha, depth and
    gradients (zero for the rest) as rendering every one of them (the cull off). In torch in float64, and
    compiled in float32 (the cull's C++ mask, as the polish runs it); both through the cull's row gather."""
    from mace_engine.render.projection import could_be_visible

    if compiled:
        request.getfixturevalue("native_built")
    dtype = torch.float32 if compiled else torch.float64
    g = wide_scene(seed=7, dtype=dtype)
    c2w, K, W, H = camera(dtype=dtype)
    assert could_be_visible(g.means_N3, g.scales_N3, torch.linalg.inv(c2w), K, W, H).float().mean() < 0.5
    params = [g.means_N3, g.quats_N4, g.scales_N3, g.opacities_N, g.sh_NK3]
    for p in params:
        p.requires_grad_(True)
    weights = torch.randn(H, W, 3, generator=torch.Generator().manual_seed(3), dtype=dtype)
    outs = []
    for cull in (True, False):
        o = render(g, c2w, K, W, H, cull=cull, compiled=compiled)
        grads = torch.autograd.grad((o.image_HW3 * weights).sum() + o.alpha_HW.sum() + o.depth_HW.sum(), params)
        outs.append((o, grads))
    (a, ga), (b, gb) = outs
    assert a.n_visible == b.n_visible > 50 and (a.alpha_HW > 0.5).float().mean() > 0.3
    # the same arithmetic on the same splats in the same order (the depth sort is stable): equal to the last bit
    for x, y in ((a.image_HW3, b.image_HW3), (a.alpha_HW, b.alpha_HW), (a.depth_HW, b.depth_HW), *zip(ga, gb)):
        assert torch.equal(x, y)
    assert (ga[0].abs().sum(-1) > 0).float().mean() < 0.5  # the culled ones' gradients are there, and zero


def test_bench_raster_times_every_path(tmp_path, native_built):
    """``mace bench raster`` on a small case: plain, fast and compiled rows side by side (it checks they draw
    the same image); a malformed list is refused, naming the option."""
    import json

    from mace_engine.cli.main import build_parser
    from mace_engine.errors import MaceError

    parser = build_parser()
    out = tmp_path / "raster.json"
    args = parser.parse_args(["bench", "raster", "--resolutions", "40x32", "--layers", "1,4", "--reps", "1",
                              "--json", str(out), "--markdown", str(tmp_path / "raster.md")])
    assert args.func(args) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["layers"], r["path"]) for r in rows] == [(1, "plain"), (1, "fast"), (1, "compiled"),
                                                       (4, "plain"), (4, "fast"), (4, "compiled")]
    assert rows[4]["gaussians"] == 4 * 40 * 32 and all(rows[i]["speedup_vs_plain"] > 0 for i in (1, 2, 4, 5))
    assert rows[5]["speedup_vs_fast"] > 0
    assert "speedup_vs_fast" in (tmp_path / "raster.md").read_text()
    args = parser.parse_args(["bench", "raster", "--resolutions", "40x32", "--layers", "4", "--reps", "1",
                              "--outside", "3", "--json", str(out)])
    assert args.func(args) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["outside"], r["path"]) for r in rows] == [(3, "compiled, no cull"), (3, "compiled")]
    assert rows[1]["gaussians"] == 4 * 4 * 40 * 32 and rows[1]["speedup_vs_no_cull"] > 0
    for bad in (["--resolutions", "320"], ["--layers", "1,zero"], ["--tiles", "0"], ["--outside", "-1"]):
        args = parser.parse_args(["bench", "raster", *bad])
        with pytest.raises(MaceError, match=bad[0]):
            args.func(args)


@pytest.mark.parametrize("dtype,opaque", [(torch.float64, False), (torch.float64, True), (torch.float32, True)])
def test_compiled_renderer_matches_torch(dtype, opaque, native_built):
    """The C++ projection, binning and compositing (``render.native``) against the torch code on the same scene:
    image, alpha, depth and every parameter's gradient, to float64 rounding (and float32's, which is what
    renders). ``opaque``: alphas hit the 0.99 cap and pixels stop at T_MIN."""
    g = scene(n=600, seed=4, dtype=dtype)
    if opaque:
        g.opacities_N = 0.95 + 0.05 * torch.rand(len(g.opacities_N), generator=torch.Generator().manual_seed(5),
                                                 dtype=dtype)
    params = [g.means_N3, g.quats_N4, g.scales_N3, g.opacities_N, g.sh_NK3]
    for p in params:
        p.requires_grad_(True)
    c2w, K, W, H = camera(W=70, H=52, dtype=dtype)  # tiles cut by both image edges
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=dtype)
    weights = torch.randn(H, W, 3, generator=torch.Generator().manual_seed(3), dtype=dtype)
    outs = []
    for compiled in (True, False):
        o = render(g, c2w, K, W, H, background_3=bg, compiled=compiled)
        loss = (o.image_HW3 * weights).sum() + o.alpha_HW.sum() + 0.1 * o.depth_HW.sum()
        outs.append((o, torch.autograd.grad(loss, params)))
    (a, ga), (b, gb) = outs
    assert (a.alpha_HW > 0.5).float().mean() > 0.3
    if opaque:
        assert (a.alpha_HW > 1 - 10 * T_MIN).any()  # some pixels ran out of transmittance
    tol = (1e-12, 1e-10) if dtype == torch.float64 else (2e-5, 1e-4)
    for x, y in ((a.image_HW3, b.image_HW3), (a.alpha_HW, b.alpha_HW), (a.depth_HW, b.depth_HW)):
        torch.testing.assert_close(x, y, atol=tol[0], rtol=0)
    for x, y in zip(ga, gb):
        assert float(y.abs().sum()) > 0
        torch.testing.assert_close(x, y, atol=tol[1] * float(y.abs().max()), rtol=tol[1])


def test_compiled_projection_matches_torch(native_built):
    """``project(compiled=True)`` against the torch code in float64 with Gaussians all around a rotated camera:
    behind it, at the near plane, far outside the image (the Jacobian's clamp), degenerate ones."""
    c2w, K, W, H = camera()
    c2w[:3, :3] = torch.linalg.matrix_exp(torch.tensor([[0, 0.1, -0.2], [-0.1, 0, 0.05], [0.2, -0.05, 0]],
                                                       dtype=torch.float64))
    w2c = torch.linalg.inv(c2w)
    g = wide_scene(seed=2)
    g.scales_N3[:5, 0] = 0.0  # flat Gaussians: still a valid 2D covariance, thanks to the low-pass
    params = [g.means_N3, g.quats_N4 * 3.0, g.scales_N3]  # quaternions not unit
    for p in params:
        p.requires_grad_(True)
    gen = torch.Generator().manual_seed(8)
    outs = []
    for compiled in (True, False):
        p = project(*params, w2c, K, W, H, compiled=compiled)
        out = (p.means2d_N2, p.depths_N, p.conics_N3)
        loss = sum((x * torch.randn(x.shape, generator=gen.manual_seed(i), dtype=x.dtype)).sum()
                   for i, x in enumerate(out))
        outs.append((p, torch.autograd.grad(loss, params)))
    (a, ga), (b, gb) = outs
    assert torch.equal(a.valid_N, b.valid_N) and torch.equal(a.radii_N, b.radii_N)
    assert 50 < int(a.valid_N.sum()) < len(a.valid_N) // 2
    for x, y in ((a.means2d_N2, b.means2d_N2), (a.depths_N, b.depths_N), (a.conics_N3, b.conics_N3)):
        torch.testing.assert_close(x, y, atol=1e-12, rtol=1e-12)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, atol=1e-12 * float(y.abs().max()), rtol=1e-10)


@pytest.mark.parametrize("tile", [4, 8, 16])
def test_compiled_binning_gives_the_torch_pairs(tile, native_built):
    """``native.native_bin`` yields exactly ``rasterize.bin_tiles``' (tile, splat) pairs with its ellipse test,
    in the same order (tile, then front to back), over tiles cut by the image's edges, splats partly off screen,
    flat and large ones, ties in depth and opacities below 1/255 (which draw nothing and bin nowhere)."""
    from mace_engine.render import native

    g = scene(n=3000, seed=7, dtype=torch.float32)
    gen = torch.Generator().manual_seed(8)
    g.means_N3 = g.means_N3 * torch.tensor([1.6, 1.6, 1.0])  # a share lands off screen, some half on
    g.scales_N3[:300, 0] *= 12.0  # long, thin ellipses across many tiles
    g.opacities_N[:200] = torch.rand(200, generator=gen) * 2 / 255  # about half below 1/255
    g.means_N3[300:400, 2] = g.means_N3[300, 2]  # ties in depth: the stable sorts keep the id order
    c2w, K, W, H = camera(W=70, H=53, dtype=torch.float32)
    w2c = torch.linalg.inv(c2w)
    p = project(g.means_N3, g.quats_N4, g.scales_N3, w2c, K, W, H)
    tile_E, splat_E = bin_tiles(p.means2d_N2, p.radii_N, p.depths_N, p.valid_N, H, W, tile, p.conics_N3,
                                g.opacities_N)
    offsets_T, native_splat_E = native.native_bin(p.means2d_N2, p.conics_N3, g.opacities_N, p.depths_N, p.valid_N,
                                                  W, H, tile)
    tw, th = (W + tile - 1) // tile, (H + tile - 1) // tile
    assert len(offsets_T) == tw * th + 1
    native_tile_E = torch.repeat_interleave(torch.arange(tw * th), offsets_T.diff())
    faint = torch.nonzero(g.opacities_N < 1 / 255).squeeze(1)
    assert 50 < len(faint) and not torch.isin(splat_E, faint).any()
    assert 0.5 * len(g.opacities_N) < int(p.valid_N.sum()) < len(g.opacities_N)  # some are off screen
    assert len(tile_E) > 2 * len(torch.unique(splat_E))  # splats cover several tiles
    assert torch.equal(native_tile_E, tile_E) and torch.equal(native_splat_E, splat_E)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_depth_order_is_torchs_stable_argsort(dtype, native_built):
    """The C++ radix sort of the depths against torch's stable argsort: ties kept in id order (-0.0 ties +0.0),
    negatives, a spread of octaves, and depths one ulp apart, in float64 too (no round trip through float32)."""
    from mace_engine.render import native

    gen = torch.Generator().manual_seed(2)
    d = torch.cat([torch.rand(5000, generator=gen, dtype=dtype) * 50, torch.full((50,), 3.0, dtype=dtype),
                   torch.tensor([0.0, -0.0, 0.0, -1.5, -1e-3, 1e30, 1e-30], dtype=dtype),
                   torch.nextafter(torch.full((20,), 2.0, dtype=dtype), torch.tensor(3.0, dtype=dtype)),
                   torch.full((20,), 2.0, dtype=dtype)])
    d = d[torch.randperm(len(d), generator=gen)]
    valid = torch.rand(len(d), generator=gen) < 0.8
    ids = valid.nonzero().squeeze(1)
    assert torch.equal(native._module.depth_order(d, valid), ids[torch.argsort(d[ids], stable=True)])
    assert len(native._module.depth_order(d, torch.zeros_like(valid))) == 0


def test_gradcheck_compiled_float64(native_built):
    """The C++ backward passes (projection and compositing) against finite differences."""
    g = scene(n=6, seed=1, degree=0)
    c2w, K, W, H = camera(W=12, H=10)
    g.means_N3 = g.means_N3 * torch.tensor([0.15, 0.15, 1.0], dtype=torch.float64)  # all on screen
    g.scales_N3 = g.scales_N3 + 0.1
    g.opacities_N = g.opacities_N.clamp(0.2, 0.8)

    def f(means, quats, scales, opac, sh):
        o = render(Gaussians(means, quats, scales, opac, sh), c2w, K, W, H, compiled=True)
        return o.image_HW3, o.alpha_HW, o.depth_HW

    inputs = [t.clone().requires_grad_(True) for t in (g.means_N3, g.quats_N4, g.scales_N3, g.opacities_N, g.sh_NK3)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_an_edited_header_rebuilds_the_compiled_renderer(tmp_path, monkeypatch):
    """torch rebuilds an extension when its sources or flags change, not its headers: the flag that carries the
    headers' digest must change with them."""
    from mace_engine.render import native

    assert native.headers_flag().startswith("-DMACE_NATIVE_HEADERS=")
    header = tmp_path / "native_constants.h"
    header.write_text(native._HEADERS[0].read_text())
    monkeypatch.setattr(native, "_HEADERS", [header])
    before = native.headers_flag()
    header.write_text(header.read_text().replace("kTMin = 1e-4", "kTMin = 2e-4"))
    assert native.headers_flag() != before


def test_compiled_renderer_can_be_turned_off():
    """``MACE_NATIVE=0``: nothing is built, the reason is said, and float32 renders composite in torch."""
    import subprocess
    import sys

    code = ("import torch; from mace_engine.render import native, Gaussians, render\n"
            "g = Gaussians(torch.tensor([[0.0, 0.0, 4.0]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.05),\n"
            "              torch.tensor([0.9]), torch.zeros(1, 1, 3))\n"
            "K = torch.tensor([[30.0, 0, 10.0], [0, 30.0, 7.0], [0, 0, 1]])\n"
            "o = render(g, torch.eye(4), K, 21, 15)\n"
            "print(native.available(), native.why_not(), round(float(o.alpha_HW.max()), 3))\n")
    env = {**__import__("os").environ, "MACE_NATIVE": "0"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["False", "MACE_NATIVE=0", "0.9"]


def test_a_lock_left_by_a_killed_build_is_removed(tmp_path, monkeypatch):
    """torch waits for ever on a build lock; one older than a build takes is removed, a fresh one is kept."""
    import os
    import time

    from mace_engine.render import native

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    folder = native._build_directory()
    assert folder.is_dir() and tmp_path in folder.parents
    lock = folder / "lock"
    lock.write_text("")
    old = time.time() - 2 * native.STALE_LOCK_S
    os.utime(lock, (old, old))
    assert native._build_directory() == folder and not lock.exists()
    lock.write_text("")  # a build running now
    native._build_directory()
    assert lock.exists()
