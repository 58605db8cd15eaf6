"""Localize one image with a map: encoder -> (routed) expert -> one 3D point per cell -> PnP."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from mace_engine.encoders import Encoder, cell_centers
from mace_engine.localize.pnp import PnPConfig, PnPResult, solve_pnp
from mace_engine.model.mapfile import SceneMap
from mace_engine.train.buffer import to_tensor


@dataclass
class LocalizeResult:
    pnp: PnPResult
    expert: int
    timings_ms: dict = field(default_factory=dict)  # encoder, head, ransac, total

    def to_dict(self) -> dict:
        """The per-frame fields every report shares (``c2w``: camera-to-world, OpenCV axes, or None)."""
        p = self.pnp
        return {"localized": p.localized, "c2w": p.c2w_44.tolist() if p.localized else None, "inliers": p.inliers,
                "inlier_ratio": p.inlier_ratio, "expert": self.expert, "reason": p.reason,
                "timings_ms": self.timings_ms}


class Localizer:
    def __init__(self, scene_map: SceneMap, encoder: Encoder, pnp: PnPConfig = PnPConfig(), bf16: bool = True):
        self.map = scene_map
        self.encoder = encoder
        self.pnp = pnp
        self.bf16 = bf16

    @torch.no_grad()
    def localize(self, image_HW3: np.ndarray, K_33: np.ndarray) -> LocalizeResult:
        """``image_HW3`` at the map's working resolution with its K (OpenCV convention)."""
        t0 = time.perf_counter()
        feats = self.encoder(to_tensor(image_HW3)[None])[0]
        t1 = time.perf_counter()
        C, h, w = feats.shape
        expert = 0
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            pts_N3 = self.map.experts[expert].points(feats.reshape(C, -1).T).float()
        t2 = time.perf_counter()
        H, W = image_HW3.shape[:2]
        pix_N2 = cell_centers(h, w, self.encoder.cell_offset_px).reshape(-1, 2).numpy()
        res = solve_pnp(pix_N2, pts_N3.numpy(), K_33, W, H, self.pnp)
        t3 = time.perf_counter()
        return LocalizeResult(res, expert, {"encoder": 1e3 * (t1 - t0), "head": 1e3 * (t2 - t1),
                                            "ransac": 1e3 * (t3 - t2), "total": 1e3 * (t3 - t0)})
