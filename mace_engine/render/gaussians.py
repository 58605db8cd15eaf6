"""``render``: Gaussians + a pinhole camera -> image, alpha and depth, differentiable in every Gaussian
parameter (means, quaternions, scales, opacities, SH)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from mace_engine.render import native
from mace_engine.render.projection import could_be_visible, project
from mace_engine.render.rasterize import rasterize
from mace_engine.render.reference import rasterize_dense
from mace_engine.render.sh import eval_sh


@dataclass
class Gaussians:
    """Torch counterpart of :class:`export.splats.SplatSet` (same conventions: world frame, (w, x, y, z)
    quaternions, linear scales, linear opacities in [0, 1], SH (N, K, 3))."""

    means_N3: torch.Tensor
    quats_N4: torch.Tensor
    scales_N3: torch.Tensor
    opacities_N: torch.Tensor
    sh_NK3: torch.Tensor


@dataclass
class RenderOutput:
    image_HW3: torch.Tensor
    alpha_HW: torch.Tensor
    depth_HW: torch.Tensor  # alpha-weighted camera-frame z (0 where nothing was drawn)
    n_visible: int


#: Below this share of Gaussians that could be seen, ``render`` projects only those, indexing them and scattering
#: their gradients back. Not tuned: with half the set in view and 8 layers a pixel the cull measured 1.16-1.31x,
#: with a quarter 1.66x (docs/results/LOG.md, "The view cull"). A view's own splats (the head's case) are all in it.
CULL_BELOW = 0.8


def render(g: Gaussians, c2w_44: torch.Tensor, K_33: torch.Tensor, width: int, height: int,
           background_3: torch.Tensor | None = None, tile: int = 4, dense: bool = False,
           fast: bool = True, cull: bool = True, compiled: bool | None = None) -> RenderOutput:
    """Render with camera-to-world ``c2w_44`` (OpenCV axes) and ``K_33`` (OpenCV pixels) at width x height.
    ``dense=True`` uses the reference rasterizer over every Gaussian (tests); ``fast=False`` the tiled path
    without its pruning, its hand-written backward and the view's cull (benchmarks). ``cull`` (fast path
    only): first drop the Gaussians that cannot reach the image (``could_be_visible``), which draws the same
    image with the same gradients, for less where a view sees a small part of the set. ``compiled``: the fast
    path's projection and compositing in C++ (True, ``native``) or torch (False); None: C++ where it is built
    and the Gaussians are float32 (float64 renders in torch: the tests' gradchecks)."""
    dtype = g.means_N3.dtype
    if compiled is None:
        compiled = fast and not dense and dtype == torch.float32 and native.available()
    c2w = c2w_44.to(dtype)
    R, t = c2w[:3, :3], c2w[:3, 3]
    w2c = torch.eye(4, dtype=dtype)
    w2c[:3, :3], w2c[:3, 3] = R.T, -R.T @ t
    if cull and fast and not dense:
        g = _in_view(g, w2c, K_33.to(dtype), width, height, compiled)
    p = project(g.means_N3, g.quats_N4, g.scales_N3, w2c, K_33.to(dtype), width, height, compiled=compiled)
    colors = eval_sh(g.sh_NK3, g.means_N3 - t)
    feats = torch.cat([colors, p.depths_N[:, None]], dim=1)  # depth rides along as a 4th channel
    if dense:
        out, alpha = rasterize_dense(p.means2d_N2, p.conics_N3, g.opacities_N, feats, p.depths_N, p.valid_N, height, width)
    else:
        out, alpha = rasterize(p.means2d_N2, p.conics_N3, g.opacities_N, feats, p.depths_N, p.radii_N, p.valid_N,
                               height, width, tile=tile, fast=fast, compiled=compiled)
    image = out[..., :3]
    if background_3 is not None:
        image = image + (1 - alpha)[..., None] * background_3.to(dtype)
    return RenderOutput(image, alpha, out[..., 3], int(p.valid_N.sum()))


def _in_view(g: Gaussians, w2c_44: torch.Tensor, K_33: torch.Tensor, width: int, height: int,
             compiled: bool) -> Gaussians:
    """``g`` cut to the Gaussians that could draw a pixel of this view, where that is few enough to pay."""
    n = len(g.opacities_N)
    keep_N = could_be_visible(g.means_N3, g.scales_N3, w2c_44, K_33, width, height, compiled=compiled)
    if n == 0 or int(keep_N.sum()) >= CULL_BELOW * n:
        return g
    fields = (g.means_N3, g.quats_N4, g.scales_N3, g.opacities_N, g.sh_NK3)
    return Gaussians(*_GatherRows.apply(keep_N.nonzero().squeeze(1), *fields))


class _GatherRows(torch.autograd.Function):
    """Rows ``index_M`` of each tensor; their gradients copied back into zeros. For indices that are unique (a
    mask's ``nonzero``), so the backward copies rows instead of accumulating them: 3.4M of 4.65M rows of the five
    tensors, forward and backward, 0.27-0.29 s against indexing's 0.47 s (its backward ``index_put_`` with
    accumulation), session 67."""

    @staticmethod
    def forward(ctx, index_M, *tensors):
        ctx.save_for_backward(index_M)
        ctx.shapes = [t.shape for t in tensors]
        return tuple(t.index_select(0, index_M) for t in tensors)

    @staticmethod
    def backward(ctx, *grads):
        (index_M,) = ctx.saved_tensors
        return (None, *(None if g is None or not need else g.new_zeros(shape).index_copy_(0, index_M, g)
                        for g, shape, need in zip(grads, ctx.shapes, ctx.needs_input_grad[1:])))


def select(g: Gaussians, index) -> Gaussians:
    """The Gaussians ``index`` (a boolean mask or indices) picks, every field alike (differentiable: gradients
    scatter back to ``g``)."""
    return Gaussians(*(t[index] for t in (g.means_N3, g.quats_N4, g.scales_N3, g.opacities_N, g.sh_NK3)))
