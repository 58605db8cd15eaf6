"""Tiled rasterization (the fast path): each splat is binned into the ``tile`` x ``tile`` pixel tiles its
3-sigma square touches, each tile's splats are depth-sorted, and tiles are composited in padded chunks
(so memory stays bounded: about ``chunk_entries`` pixel-splat pairs at a time)."""
from __future__ import annotations

import torch

from mace_engine.render.composite import composite


def pixel_grid(height: int, width: int, dtype=torch.float32) -> torch.Tensor:
    """(H, W, 2) pixel centres (u, v), OpenCV convention."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    return torch.stack([u, v], dim=-1)


def bin_tiles(means2d_N2: torch.Tensor, radii_N: torch.Tensor, depths_N: torch.Tensor, valid_N: torch.Tensor,
              height: int, width: int, tile: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(tile id, splat id) pairs sorted by tile, then depth (front first). No gradient."""
    with torch.no_grad():
        tw, th = (width + tile - 1) // tile, (height + tile - 1) // tile
        ids = torch.nonzero(valid_N).squeeze(1)
        ids = ids[torch.argsort(depths_N[ids], stable=True)]  # depth order first; the stable tile sort keeps it
        m, r = means2d_N2[ids].float(), radii_N[ids].float()
        x0 = torch.floor((m[:, 0] - r) / tile).clamp(0, tw - 1).long()
        x1 = torch.floor((m[:, 0] + r) / tile).clamp(0, tw - 1).long()
        y0 = torch.floor((m[:, 1] - r) / tile).clamp(0, th - 1).long()
        y1 = torch.floor((m[:, 1] + r) / tile).clamp(0, th - 1).long()
        nx, ny = x1 - x0 + 1, y1 - y0 + 1
        counts = nx * ny
        splat = torch.repeat_interleave(ids, counts)
        first = torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
        k = torch.arange(int(counts.sum()), dtype=torch.long) - first
        nx_r = torch.repeat_interleave(nx, counts)
        tx = torch.repeat_interleave(x0, counts) + k % nx_r
        ty = torch.repeat_interleave(y0, counts) + k // nx_r
        tile_id = ty * tw + tx
        order = torch.argsort(tile_id, stable=True)
        return tile_id[order], splat[order]


def rasterize(means2d_N2, conics_N3, opacities_N, colors_NC, depths_N, radii_N, valid_N, height: int, width: int,
              background_C: torch.Tensor | None = None, tile: int = 4, chunk_entries: int = 8_000_000):
    """Image (H, W, C) and alpha (H, W) = 1 - final transmittance; differentiable in means2d, conics,
    opacities and colours."""
    C = colors_NC.shape[1]
    dtype = means2d_N2.dtype
    tw, th = (width + tile - 1) // tile, (height + tile - 1) // tile
    tile_id, splat = bin_tiles(means2d_N2, radii_N, depths_N, valid_N, height, width, tile)
    counts = torch.bincount(tile_id, minlength=tw * th)
    starts = torch.cumsum(counts, 0) - counts
    grid = pixel_grid(th * tile, tw * tile, dtype)  # padded to whole tiles; cropped at the end
    tiles_pix = grid.reshape(th, tile, tw, tile, 2).permute(0, 2, 1, 3, 4).reshape(th * tw, tile * tile, 2)
    out_color = torch.zeros(th * tw, tile * tile, C, dtype=dtype)
    out_T = torch.ones(th * tw, tile * tile, dtype=dtype)
    busy = torch.nonzero(counts).squeeze(1)
    # chunks of tiles with about chunk_entries (pixel, splat) pairs each, tiles of similar load together
    busy = busy[torch.argsort(counts[busy])]
    P = tile * tile
    i = 0
    colors_parts, T_parts, idx_parts = [], [], []
    while i < len(busy):
        g = int(counts[busy[i]])
        n = 1
        while i + n < len(busy) and (n + 1) * P * int(counts[busy[i + n]]) <= chunk_entries:
            n += 1
        tiles = busy[i:i + n]
        G = int(counts[tiles].max())
        slot = torch.arange(G)
        present = slot[None, :] < counts[tiles][:, None]
        gidx = torch.where(present, starts[tiles][:, None] + slot[None, :], torch.zeros_like(slot)[None, :])
        sid = splat[gidx]
        col, T = composite(tiles_pix[tiles], means2d_N2[sid], conics_N3[sid], opacities_N[sid], colors_NC[sid], present)
        colors_parts.append(col)
        T_parts.append(T)
        idx_parts.append(tiles)
        i += n
        del g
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
