"""What the frozen localizer gives the splat head for one view: the photo, encoder features, and a
per-pixel depth along each pixel's own ray (from the routed expert's scene coordinates, in that view's
camera frame), plus the camera. Poses: camera-to-world, OpenCV axes; K at the map's working resolution."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mace_engine.data import Frame
from mace_engine.data.images import load_frame_image
from mace_engine.encoders.base import STRIDE
from mace_engine.localize.localizer import Localizer
from mace_engine.train.buffer import to_tensor

DEPTH_RANGE = (0.05, 1000.0)


@dataclass(frozen=True)
class ViewDepth:
    """A view's camera and per-pixel depth, without its photo and features: what fusing views needs
    (``fusion.py``); small enough to keep for every photo of a run."""

    c2w_44: torch.Tensor  # camera-to-world, OpenCV axes
    K_33: torch.Tensor  # pixels, at depth_HW's resolution
    depth_HW: torch.Tensor  # camera-frame z along each pixel's own ray

    def pixel_width(self) -> float:
        """Width of one pixel at the view's median depth, in world units (scales a merge voxel)."""
        return float(self.depth_HW.median()) / float(self.K_33[0, 0])


@dataclass
class SplatView:
    name: str
    image_3HW: torch.Tensor  # [0, 1]
    feats_Chw: torch.Tensor
    logdepth_1hw: torch.Tensor  # log camera-frame z of the expert's point per cell
    depth_HW: torch.Tensor  # upsampled to pixels
    K_33: torch.Tensor
    c2w_44: torch.Tensor
    expert: int

    @property
    def size(self) -> tuple[int, int]:
        return self.image_3HW.shape[2], self.image_3HW.shape[1]

    def depth_view(self) -> ViewDepth:
        return ViewDepth(self.c2w_44, self.K_33, self.depth_HW)

    def pixel_width(self) -> float:
        return self.depth_view().pixel_width()

    def centres_N3(self) -> torch.Tensor:
        """Each pixel back-projected along its own ray to ``depth_HW`` (world frame), row-major."""
        W, H = self.size
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
        rays = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3) @ torch.linalg.inv(self.K_33).T
        cam = rays * self.depth_HW.reshape(-1, 1)
        return cam @ self.c2w_44[:3, :3].T + self.c2w_44[:3, 3]


def nearest_poses(c2w_44: np.ndarray, others_c2w: list[np.ndarray], k: int) -> list[int]:
    """Indices of the ``k`` poses of ``others_c2w`` (camera-to-world) closest to ``c2w_44`` in position, with
    viewing direction as a tie-break (1 world unit per 90 degrees between the optical axes)."""
    c, f = c2w_44[:3, 3], c2w_44[:3, 2]
    cost = [np.linalg.norm(o[:3, 3] - c) + (1 - float(o[:3, 2] @ f)) for o in others_c2w]
    return [int(i) for i in np.argsort(cost, kind="stable")[:k]]


def upsample_depth(logdepth_1hw: torch.Tensor, H: int, W: int, cell_offset_px: float) -> torch.Tensor:
    """Bilinear in log depth, at the exact cell positions (cell j sits at pixel 8 j + offset)."""
    h, w = logdepth_1hw.shape[-2:]
    u = (torch.arange(W, dtype=torch.float32) - cell_offset_px) / STRIDE
    v = (torch.arange(H, dtype=torch.float32) - cell_offset_px) / STRIDE
    gx = 2 * u / max(w - 1, 1) - 1
    gy = 2 * v / max(h - 1, 1) - 1
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)[None]
    out = F.grid_sample(logdepth_1hw[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=True)
    return torch.exp(out[0, 0])


def make_view(localizer: Localizer, frame: Frame, c2w_44: np.ndarray | None = None,
              expert: int | None = None, feats_Chw: torch.Tensor | None = None) -> SplatView:
    """The view of ``frame`` at the map's working resolution; ``c2w_44`` overrides its pose (e.g. the
    localized one for a photo without ground truth), ``expert`` the gate's choice of expert (e.g. the one
    whose points localized it). ``feats_Chw``: the image's encoder features when already computed (e.g.
    ``LocalizeResult.feats_Chw``; then ``expert`` must be given): the encoder and gate do not run again."""
    image, K = load_frame_image(frame, localizer.map.short_side)
    if feats_Chw is None:
        feats, pts_N3, routed, _ = localizer.predict(image)
        expert = routed if expert is None else expert
        if expert != routed:
            pts_N3 = localizer.expert_points(feats, expert)
    else:
        if expert is None:
            raise ValueError("make_view: feats_Chw without expert (the gate does not run on given features)")
        feats, pts_N3 = feats_Chw, localizer.expert_points(feats_Chw, expert)
    C, h, w = feats.shape
    c2w = torch.as_tensor(frame.c2w_44 if c2w_44 is None else c2w_44, dtype=torch.float32)
    cam_N3 = (pts_N3 - c2w[:3, 3]) @ c2w[:3, :3]  # world -> camera: R^T (X - t)
    z = cam_N3[:, 2].clamp(*DEPTH_RANGE).reshape(1, h, w)
    H, W = image.shape[:2]
    img = to_tensor(np.ascontiguousarray(image))
    logdepth = torch.log(z)
    return SplatView(frame.name, img, feats, logdepth, upsample_depth(logdepth, H, W, localizer.encoder.cell_offset_px),
                     torch.as_tensor(K, dtype=torch.float32), c2w, expert)
