"""What every encoder provides: ``(B, 3, H, W)`` float RGB in [0, 1] -> ``(B, C, ceil(H/8), ceil(W/8))``.

Cell (i, j) of the feature map stands for the pixel (8j + o, 8i + o) in OpenCV's pixel convention, the
pixel a scene coordinate is regressed for; the offset ``o`` is the encoder's (``cell_offset_px``): where
its receptive field is centred (XFeat: 0, as XFeat's own dense matcher places cells).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

STRIDE = 8


@dataclass(frozen=True)
class EncoderInfo:
    """How to rebuild an encoder: ``spec`` ("xfeat" or "ace:PATH"), its feature width and a hash of
    its weights (a map refuses an encoder whose weights differ from the ones it was built with)."""

    spec: str
    channels: int
    weights_sha256: str

    def to_dict(self) -> dict:
        return {"spec": self.spec, "channels": self.channels, "weights_sha256": self.weights_sha256}


def cell_centers(h_cells: int, w_cells: int, offset_px: float) -> torch.Tensor:
    """Pixels (OpenCV convention) of a feature grid's cells, ``(h_cells, w_cells, 2)`` as (u, v)."""
    v, u = torch.meshgrid(torch.arange(h_cells, dtype=torch.float32), torch.arange(w_cells, dtype=torch.float32),
                          indexing="ij")
    return torch.stack([u, v], dim=-1) * STRIDE + offset_px


def pad_to_multiple(image_B3HW: torch.Tensor, multiple: int) -> torch.Tensor:
    """Pad right/bottom (replicate) so H, W are multiples of ``multiple``; pixels keep their coordinates."""
    H, W = image_B3HW.shape[-2:]
    ph, pw = (-H) % multiple, (-W) % multiple
    if ph == 0 and pw == 0:
        return image_B3HW
    return F.pad(image_B3HW, (0, pw, 0, ph), mode="replicate")


class Encoder(nn.Module):
    """Frozen feature extractor. Subclasses implement ``_features`` on a padded batch."""

    info: EncoderInfo
    pad_multiple: int = STRIDE
    cell_offset_px: float = 0.0

    @property
    def channels(self) -> int:
        return self.info.channels

    @torch.no_grad()
    def forward(self, image_B3HW: torch.Tensor) -> torch.Tensor:
        H, W = image_B3HW.shape[-2:]
        feats = self._features(pad_to_multiple(image_B3HW, self.pad_multiple))
        return feats[:, :, : -(-H // STRIDE), : -(-W // STRIDE)]

    def _features(self, image_B3HW: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError
