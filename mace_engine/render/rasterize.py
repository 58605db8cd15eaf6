"""Tiled rasterization (the fast path): each splat is binned into the ``tile`` x ``tile`` pixel tiles its
visible ellipse meets, each tile's splats are depth-sorted, and tiles are composited in padded chunks
(so memory stays bounded: about ``chunk_entries`` pixel-splat pairs at a time).

Before a differentiable pass over long lists (many Gaussians behind each pixel, as in a merged scene), a
no-gradient pass drops the (tile, splat) pairs that draw nothing at any of the tile's pixels (behind opaque
splats, or missing every pixel centre): exact, since such a pair composites as a factor of 1 and has zero
gradient. The compositor's backward is hand-written (``composite.fused_composite``) and keeps no per-pair
intermediates between the passes. Where the compiled renderer is built (``native``), it bins and composites
instead: one pixel at a time along its tile's list, stopping where the pixel is opaque, so neither padding nor
the pruning pass is needed. ``fast=False`` is the plain path, for benchmarks: 3-sigma squares, every pair,
autograd through ``composite.composite``.
"""
from __future__ import annotations

import torch

from mace_engine.render import native
from mace_engine.render.composite import ALPHA_MIN, composite, fused_composite, splat_alphas
from mace_engine.render.projection import CUTOFF_SIGMA


#: Prune only where a busy tile's list is longer than this on average (pairs per tile, the ellipse test's).
#: One Gaussian per pixel, the head's output, gives 66 at 4-px tiles and nothing to prune (the pass cost 0.15
#: of 0.5 s at 320x240); the fox's fused merged set gives 356, of which 61 % draw nothing.
PRUNE_MIN_LIST = 128

#: The compiled path's tile (px). Smaller tiles mean shorter lists per pixel but more (tile, splat) pairs to bin:
#: a 320x240 step (projection, binning, compositing, backward) took 0.100 / 0.109 / 0.168 s at 4 / 8 / 16 px with
#: one Gaussian per pixel and 0.367 / 0.319 / 0.390 s with 8 layers (docs/results/LOG.md, "A compiled renderer").
NATIVE_TILE = 8


def pixel_grid(height: int, width: int, dtype=torch.float32) -> torch.Tensor:
    """(H, W, 2) pixel centres (u, v), OpenCV convention."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    return torch.stack([u, v], dim=-1)


def ellipse_box_min(dx_lo, dx_hi, dy_lo, dy_hi, conics_E3: torch.Tensor) -> torch.Tensor:
    """The least Mahalanobis^2 a*dx^2 + 2b*dx*dy + c*dy^2 over the box of offsets (pixel - mean)
    [dx_lo, dx_hi] x [dy_lo, dy_hi]: 0 when the mean is inside, else the least over its four edges (the
    form is convex, so its minimum over the box lies on the boundary)."""
    a, b, c = conics_E3.unbind(-1)

    def q(dx, dy):
        return a * dx * dx + 2 * b * dx * dy + c * dy * dy

    best = torch.minimum(q(dx_lo, (-b * dx_lo / c).clamp(dy_lo, dy_hi)), q(dx_hi, (-b * dx_hi / c).clamp(dy_lo, dy_hi)))
    best = torch.minimum(best, q((-b * dy_lo / a).clamp(dx_lo, dx_hi), dy_lo))
    best = torch.minimum(best, q((-b * dy_hi / a).clamp(dx_lo, dx_hi), dy_hi))
    inside = (dx_lo <= 0) & (dx_hi >= 0) & (dy_lo <= 0) & (dy_hi >= 0)
    return torch.where(inside, torch.zeros_like(best), best)


def bin_tiles(means2d_N2: torch.Tensor, radii_N: torch.Tensor, depths_N: torch.Tensor, valid_N: torch.Tensor,
              height: int, width: int, tile: int, conics_N3: torch.Tensor | None = None,
              opacities_N: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(tile id, splat id) pairs sorted by tile, then depth (front first). No gradient. With conics and
    opacities, a pair is kept only where the splat's visible ellipse (alpha >= 1/255 and within the
    3-sigma cut-off) meets the tile's pixel box; without, every tile of its 3-sigma square."""
    with torch.no_grad():
        tw, th = (width + tile - 1) // tile, (height + tile - 1) // tile
        ids = torch.nonzero(valid_N).squeeze(1)
        ids = ids[torch.argsort(depths_N[ids], stable=True)]  # depth order first; the stable tile sort keeps it
        m = means2d_N2[ids].float()
        if conics_N3 is None:
            ex = ey = radii_N[ids].float()
        else:
            # the visible ellipse, a*dx^2 + 2b*dx*dy + c*dy^2 <= reach: its bounding box, not the 3-sigma square
            # alpha = opacity * exp(-maha^2 / 2) >= ALPHA_MIN, and the 3-sigma cut-off
            reach = (2 * torch.log(opacities_N[ids].float().clamp_min(1e-30) / ALPHA_MIN)).clamp_max(CUTOFF_SIGMA ** 2)
            conic = conics_N3[ids].float()
            det = (conic[:, 0] * conic[:, 2] - conic[:, 1] ** 2).clamp_min(1e-30)
            ex = torch.sqrt(reach * conic[:, 2] / det) * 1.001 + 1e-3  # margins: rounding never drops a drawn pair
            ey = torch.sqrt(reach * conic[:, 0] / det) * 1.001 + 1e-3
        x0 = torch.floor((m[:, 0] - ex) / tile).clamp(0, tw - 1).long()
        x1 = torch.floor((m[:, 0] + ex) / tile).clamp(0, tw - 1).long()
        y0 = torch.floor((m[:, 1] - ey) / tile).clamp(0, th - 1).long()
        y1 = torch.floor((m[:, 1] + ey) / tile).clamp(0, th - 1).long()
        nx, ny = x1 - x0 + 1, y1 - y0 + 1
        counts = nx * ny
        rep = torch.repeat_interleave(torch.arange(len(ids)), counts)
        k = torch.arange(len(rep), dtype=torch.long) - (torch.cumsum(counts, 0) - counts)[rep]
        nx_r = nx[rep]
        tx, ty = x0[rep] + k % nx_r, y0[rep] + k // nx_r
        if conics_N3 is not None and len(rep):
            # one gather of a packed per-splat table instead of one per quantity
            table = torch.cat([m, conic, reach[:, None]], dim=1)[rep]
            dx_lo, dy_lo = (tx * tile).float() - table[:, 0], (ty * tile).float() - table[:, 1]
            box_min = ellipse_box_min(dx_lo, dx_lo + (tile - 1), dy_lo, dy_lo + (tile - 1), table[:, 2:5])
            near = box_min <= table[:, 5] * 1.001 + 1e-3
            rep, tx, ty = rep[near], tx[near], ty[near]
        tile_id = ty * tw + tx
        order = torch.argsort(tile_id, stable=True)
        return tile_id[order], ids[rep[order]]


def tile_chunks(counts_T: torch.Tensor, pixels_per_tile: int, chunk_entries: int):
    """The busy tiles in chunks of about ``chunk_entries`` (pixel, splat) pairs, tiles of similar load
    together (so padding to the chunk's longest list stays small). Yields (tile ids (B,), entry index
    (B, G) into the tile-sorted entries, present (B, G))."""
    starts = torch.cumsum(counts_T, 0) - counts_T
    busy = torch.nonzero(counts_T).squeeze(1)
    busy = busy[torch.argsort(counts_T[busy])]
    loads = counts_T[busy].tolist()
    i = 0
    while i < len(busy):
        n = 1
        while i + n < len(busy) and (n + 1) * pixels_per_tile * loads[i + n] <= chunk_entries:
            n += 1
        tiles = busy[i:i + n]
        slot = torch.arange(loads[i + n - 1])
        present = slot[None, :] < counts_T[tiles][:, None]
        gidx = torch.where(present, starts[tiles][:, None] + slot[None, :], torch.zeros_like(slot)[None, :])
        yield tiles, gidx, present
        i += n


def tile_pixels(height: int, width: int, tile: int, dtype) -> torch.Tensor:
    """(tiles, tile * tile, 2) pixel centres of each tile, row-major tiles, padded to whole tiles."""
    tw, th = (width + tile - 1) // tile, (height + tile - 1) // tile
    grid = pixel_grid(th * tile, tw * tile, dtype)
    return grid.reshape(th, tile, tw, tile, 2).permute(0, 2, 1, 3, 4).reshape(th * tw, tile * tile, 2)


def contributing(tile_id_E, splat_E, tiles_pix, means2d_N2, conics_N3, opacities_N, chunk_entries: int):
    """The (tile, splat) entries whose alpha is non-zero at some pixel of the tile, order kept. A dropped
    entry composites as alpha 0 (a factor of exactly 1) and gets no gradient, so dropping it changes
    nothing but the cost: in a merged scene most of a tile's list is behind opaque splats."""
    with torch.no_grad():
        counts = torch.bincount(tile_id_E, minlength=len(tiles_pix))
        keep_E = torch.zeros(len(tile_id_E), dtype=torch.bool)
        for tiles, gidx, present in tile_chunks(counts, tiles_pix.shape[1], chunk_entries):
            sid = splat_E[gidx]
            alpha = splat_alphas(tiles_pix[tiles], means2d_N2[sid], conics_N3[sid], opacities_N[sid], present)[0]
            used = (alpha > 0).any(dim=1) & present
            keep_E[gidx[used]] = True
        return tile_id_E[keep_E], splat_E[keep_E]


def rasterize(means2d_N2, conics_N3, opacities_N, colors_NC, depths_N, radii_N, valid_N, height: int, width: int,
              background_C: torch.Tensor | None = None, tile: int = 4, chunk_entries: int = 8_000_000,
              fast: bool = True, compiled: bool | None = None):
    """Image (H, W, C) and alpha (H, W) = 1 - final transmittance; differentiable in means2d, conics,
    opacities and colours. ``fast=False``: the plain path (3-sigma squares, no pruning, autograd's
    backward), the same values; kept so ``mace bench raster`` measures what the fast path buys. ``compiled``
    (fast path only): bin and composite with ``native`` in ``NATIVE_TILE`` px tiles (then ``tile`` is not
    used); None: wherever it is built and the inputs are float32."""
    dtype = means2d_N2.dtype
    if compiled is None:
        compiled = fast and dtype == torch.float32 and native.available()
    if compiled:
        offsets, splat = native.native_bin(means2d_N2, conics_N3, opacities_N, depths_N, valid_N, width, height,
                                           NATIVE_TILE)
        img, T = native.native_composite(means2d_N2, conics_N3, opacities_N, colors_NC, offsets, splat, width,
                                         height, NATIVE_TILE)
        if background_C is not None:
            img = img + T[..., None] * background_C
        return img, 1.0 - T
    C = colors_NC.shape[1]
    tw, th = (width + tile - 1) // tile, (height + tile - 1) // tile
    tiles_pix = tile_pixels(height, width, tile, dtype)
    if fast:
        tile_id, splat = bin_tiles(means2d_N2, radii_N, depths_N, valid_N, height, width, tile, conics_N3, opacities_N)
    else:
        tile_id, splat = bin_tiles(means2d_N2, radii_N, depths_N, valid_N, height, width, tile)
    needs_grad = any(t.requires_grad for t in (means2d_N2, conics_N3, opacities_N, colors_NC))
    # worth a pass of its own only when a backward follows and the lists are long: it then runs on the
    # pruned lists
    if (fast and torch.is_grad_enabled() and needs_grad
            and len(tile_id) > PRUNE_MIN_LIST * max(1, int(torch.unique_consecutive(tile_id).numel()))):
        tile_id, splat = contributing(tile_id, splat, tiles_pix, means2d_N2, conics_N3, opacities_N, chunk_entries)
    counts = torch.bincount(tile_id, minlength=tw * th)
    out_color = torch.zeros(th * tw, tile * tile, C, dtype=dtype)
    out_T = torch.ones(th * tw, tile * tile, dtype=dtype)
    colors_parts, T_parts, idx_parts = [], [], []
    for tiles, gidx, present in tile_chunks(counts, tile * tile, chunk_entries):
        sid = splat[gidx]
        col, T = (fused_composite if fast else composite)(tiles_pix[tiles], means2d_N2[sid], conics_N3[sid],
                                                          opacities_N[sid], colors_NC[sid], present)
        colors_parts.append(col)
        T_parts.append(T)
        idx_parts.append(tiles)
    if idx_parts:
        idx = torch.cat(idx_parts)
        out_color = out_color.index_put((idx,), torch.cat(colors_parts))
        out_T = out_T.index_put((idx,), torch.cat(T_parts))
    img = out_color.reshape(th, tw, tile, tile, C).permute(0, 2, 1, 3, 4).reshape(th * tile, tw * tile, C)
    T = out_T.reshape(th, tw, tile, tile).permute(0, 2, 1, 3).reshape(th * tile, tw * tile)
    img, T = img[:height, :width], T[:height, :width]
    if background_C is not None:
        img = img + T[..., None] * background_C
    return img, 1.0 - T
