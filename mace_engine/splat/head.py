"""The Gaussian head: encoder features (stride 8) + the photo + the localizer's depth -> one Gaussian per
pixel (opacity, colour, scale, rotation); centres are the localizer's points, fixed.

Centres: the per-cell camera-frame depth of the routed expert's points is upsampled bilinearly and each
pixel is back-projected along its own ray (rather than interpolating world points, which would leave
centres off their pixels' rays at depth edges), so the head's job is appearance and shape, not position.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class GaussianHeadConfig:
    in_channels: int = 64
    width: int = 64
    #: initial Gaussian size in pixel footprints (scale = footprint x this x exp(predicted log factor))
    init_scale_px: float = 0.7
    init_opacity: float = 0.9


class GaussianHead(nn.Module):
    """Three x2 upsampling stages from stride 8, each fed a resized copy of the photo; an 11-channel output
    (1 opacity, 3 colour, 3 log scale, 4 rotation) per pixel."""

    def __init__(self, cfg: GaussianHeadConfig = GaussianHeadConfig()):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.stem = nn.Conv2d(cfg.in_channels + 1, w, 1)
        self.up = nn.ModuleList([nn.Conv2d(w + 3, w, 3, padding=1), nn.Conv2d(w + 3, w // 2, 3, padding=1),
                                 nn.Conv2d(w // 2 + 3, w // 2, 3, padding=1)])
        self.out = nn.Conv2d(w // 2 + 3, 11, 3, padding=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, feats_BCHW: torch.Tensor, image_B3HW: torch.Tensor, logdepth_B1hw: torch.Tensor) -> dict:
        """``image`` in [0, 1] at the target resolution; ``logdepth`` log camera-frame depth per cell."""
        H, W = image_B3HW.shape[-2:]
        x = F.relu(self.stem(torch.cat([feats_BCHW, logdepth_B1hw], dim=1)))
        sizes = [((H + 3) // 4, (W + 3) // 4), ((H + 1) // 2, (W + 1) // 2), (H, W)]
        for conv, size in zip(self.up, sizes):
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
            img = F.interpolate(image_B3HW, size=size, mode="bilinear", align_corners=False, antialias=True)
            x = F.relu(conv(torch.cat([x, img], dim=1)))
        o = self.out(torch.cat([x, image_B3HW], dim=1))
        c = self.cfg
        logit_img = torch.logit(image_B3HW.clamp(0.02, 0.98))
        quat = o[:, 7:11] + torch.tensor([1.0, 0, 0, 0], dtype=o.dtype).view(1, 4, 1, 1)
        return {"opacity": torch.sigmoid(o[:, 0:1] + torch.logit(torch.tensor(c.init_opacity))),
                "color": torch.sigmoid(o[:, 1:4] + logit_img),  # starts as the photo itself
                "scale_factor": c.init_scale_px * torch.exp(o[:, 4:7].clamp(-4, 3)),
                "quat": quat / quat.norm(dim=1, keepdim=True)}


HEAD_FILE = "gaussian_head.pt"  # what ``mace splat -o DIR`` writes in DIR (the head's state_dict)


def head_from_state_dict(state_dict: dict) -> GaussianHead:
    """A head with the architecture its weights imply (feature channels, width), loaded strictly: a
    ``gaussian_head.pt`` of ``mace splat`` describes itself."""
    stem_W = state_dict["stem.weight"]  # (width, in_channels + 1 log-depth channel, 1, 1)
    head = GaussianHead(GaussianHeadConfig(in_channels=int(stem_W.shape[1]) - 1, width=int(stem_W.shape[0])))
    head.load_state_dict(state_dict)
    return head.eval()
