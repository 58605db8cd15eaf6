"""Dense reference rasterizer: every pixel against every (depth-sorted) splat, no tiles, no binning.
Slow and memory-hungry by design: small cases only. The tiled fast path must agree with it."""
from __future__ import annotations

import torch

from mace_engine.render.composite import composite
from mace_engine.render.rasterize import pixel_grid


def rasterize_dense(means2d_N2, conics_N3, opacities_N, colors_NC, depths_N, valid_N, height: int, width: int,
                    background_C: torch.Tensor | None = None):
    order = torch.argsort(torch.where(valid_N, depths_N, torch.full_like(depths_N, float("inf"))), stable=True)
    pix = pixel_grid(height, width, means2d_N2.dtype).reshape(1, -1, 2)
    col, T = composite(pix, means2d_N2[order][None], conics_N3[order][None], opacities_N[order][None],
                       colors_NC[order][None], valid_N[order][None])
    img, T = col[0].reshape(height, width, -1), T[0].reshape(height, width)
    if background_C is not None:
        img = img + T[..., None] * background_C
    return img, 1.0 - T
