"""How much texture each feature cell sees: the spread of grey levels in the 8x8 window centred on the
cell's pixel.

Sky, bare road and blank walls give a cell no local evidence of where it lies: its scene coordinate is a
guess from context, its reprojection loss spends training steps on it and, at query time, it is an
outlier RANSAC must reject. Mapping can skip such cells (``BufferConfig.min_cell_std``) and the localizer
then skips them too (the map records the threshold). Measured on the default town (320x240): 41 % of the
cells have a spread under 1 grey level and 61 % under 2.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from mace_engine.encoders.base import STRIDE


def cell_texture(image_HW3: np.ndarray, offset_px: float) -> torch.Tensor:
    """``(ceil(H / 8), ceil(W / 8))`` float: standard deviation of the grey level (0..255) over the 8x8
    window centred on each cell's pixel ``(8 j + offset_px, 8 i + offset_px)``; the image is extended by
    replicating its border."""
    grey_11HW = torch.from_numpy(np.ascontiguousarray(image_HW3, dtype=np.float32).mean(axis=2))[None, None]
    H, W = grey_11HW.shape[-2:]
    h, w = -(-H // STRIDE), -(-W // STRIDE)
    lead = STRIDE // 2 - int(round(offset_px))  # window [c - 4, c + 4) for a cell at pixel c
    if lead < 0:
        grey_11HW = grey_11HW[..., -lead:, -lead:]
        lead = 0
    H, W = grey_11HW.shape[-2:]
    right, bottom = max(0, w * STRIDE - lead - W), max(0, h * STRIDE - lead - H)
    g = F.pad(grey_11HW, (lead, right, lead, bottom), mode="replicate")
    mean = F.avg_pool2d(g, STRIDE)[0, 0, :h, :w]
    mean_sq = F.avg_pool2d(g * g, STRIDE)[0, 0, :h, :w]
    return (mean_sq - mean * mean).clamp(min=0.0).sqrt()


def textured_cells(image_HW3: np.ndarray, offset_px: float, min_std: float) -> torch.Tensor:
    """``(h, w)`` bool: cells whose grey-level spread is at least ``min_std`` (all cells when 0)."""
    tex_hw = cell_texture(image_HW3, offset_px)
    return tex_hw >= min_std if min_std > 0 else torch.ones_like(tex_hw, dtype=torch.bool)
