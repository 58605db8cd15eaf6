"""ACE's reprojection loss.

For each cell: predicted world point -> camera frame (ground-truth world-to-camera) -> pixel (K). The
L1 pixel error goes through a tanh soft clamp ``c * tanh(e / c)`` whose width ``c`` shrinks from
``clamp_max_px`` to ``clamp_min_px`` on ACE's circular schedule. Cells whose prediction is behind or
too close to the camera (z < ``depth_min``), too far (z > ``depth_max``) or off by more than
``max_reproj_px`` are pulled (L1, in the camera frame) toward a proxy point ``proxy_depth`` along
their pixel's ray instead. Valid cells also pay ``depth_prior`` per unit of |z - proxy_depth| (a depth
prior; 0 gives ACE's loss exactly). Valid cells with a triangulated target point (``train.triangulate``)
also pay ``triangulation`` per unit of relative depth error |z - z_t| / z_t, z_t the target's
camera-frame depth. Distances are in the capture's unit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class LossConfig:
    clamp_max_px: float = 50.0
    clamp_min_px: float = 1.0
    depth_min: float = 0.1
    depth_max: float = 1000.0
    max_reproj_px: float = 1000.0
    proxy_depth: float = 10.0
    #: Loss per unit of depth (px per capture unit) pulling valid cells' camera-frame depth toward
    #: ``proxy_depth``: a Laplace depth prior (as in Bian et al., "Scene Coordinate Reconstruction Priors",
    #: 2025). The reprojection loss leaves a point's depth along its ray free where the views do not pin
    #: it; on the default town's streets (cameras of one pass share their heading) such points drifted
    #: to 3-90x their depth, consistent in every mapping view and wrong in every query. Views that do pin a
    #: depth outweigh 0.05 px per unit. One region's expert of the default town (1200 steps), its queries:
    #: 0 -> 65 / 62 cm (seeds 0 / 1), 0.02 -> 56, 0.05 -> 53 / 48, 0.1 -> 54, 0.2 -> 57 cm; region 1
    #: 240 -> 34 cm (docs/results/LOG.md, "Depth prior"). 0: ACE's loss.
    depth_prior: float = 0.05
    #: Loss (px) per unit of relative depth error against a cell's triangulated target, where it has one
    #: (``train.triangulate``: keypoints of neighbouring mapping frames triangulated with the poses). The
    #: depth the views leave free was the default town's remaining error; one region's expert (1200 steps),
    #: its queries: 10 -> 36.9 cm, 40 -> 35.0 / 28.9 cm (seeds 0 / 1), 120 -> 38.7 cm, against 50.4 / 46.3 cm
    #: without; the K = 4 map at 6000 iterations 49.6 -> 24.6 cm (docs/results/LOG.md, "Triangulated depth targets").
    #: 0: no term (ACE's loss plus the prior).
    triangulation: float = 40.0


def soft_clamp_width(progress: float, cfg: LossConfig) -> float:
    """ACE's circular schedule: slow at first, fast at the end; ``progress`` in [0, 1]."""
    w = 1.0 - math.sqrt(max(0.0, 1.0 - min(1.0, progress) ** 2))
    return cfg.clamp_min_px + (1.0 - w) * (cfg.clamp_max_px - cfg.clamp_min_px)


def _project(pred_world_N3, pixel_N2, w2c_N34, K_N33, cfg: LossConfig):
    """Camera-frame points (N, 3), L1 pixel errors (N,) and the validity mask (bool, N)."""
    cam_N3 = torch.einsum("nij,nj->ni", w2c_N34[:, :, :3], pred_world_N3) + w2c_N34[:, :, 3]
    z_N = cam_N3[:, 2]
    proj_N3 = torch.einsum("nij,nj->ni", K_N33, cam_N3)
    px_N2 = proj_N3[:, :2] / z_N.clamp(min=cfg.depth_min)[:, None]
    err_N = (px_N2 - pixel_N2).abs().sum(dim=1)
    valid_N = (z_N >= cfg.depth_min) & (z_N <= cfg.depth_max) & (err_N <= cfg.max_reproj_px)
    return cam_N3, err_N, valid_N


def _proxy_targets(pixel_M2, K_M33, cfg: LossConfig):
    """(M, 3) camera-frame points ``proxy_depth`` along the pixels' rays (z = proxy_depth)."""
    ones = torch.ones_like(pixel_M2[:, :1])
    return cfg.proxy_depth * torch.linalg.solve(K_M33, torch.cat([pixel_M2, ones], dim=1))


def _invalid_terms(cam_M3, pixel_M2, K_M33, cfg: LossConfig):
    """(M,) the term of an invalid cell: L1 distance (camera frame) to its proxy point."""
    return (cam_M3 - _proxy_targets(pixel_M2, K_M33, cfg)).abs().sum(dim=1)


def _target_depths(target_N3, w2c_N34):
    """(N,) camera-frame depth of each cell's target point (NaN where it has none)."""
    return torch.einsum("nj,nj->n", w2c_N34[:, 2, :3], target_N3) + w2c_N34[:, 2, 3]


def _valid_terms(cam_N3, err_N, clamp_px: float, cfg: LossConfig, target_z_N=None):
    """(N,) the term of a valid cell: its soft-clamped pixel error plus the depth prior (and the
    triangulation term where ``target_z_N`` is finite)."""
    terms_N = clamp_px * torch.tanh(err_N / clamp_px)
    if cfg.depth_prior > 0:
        terms_N = terms_N + cfg.depth_prior * (cam_N3[:, 2] - cfg.proxy_depth).abs()
    if cfg.triangulation > 0 and target_z_N is not None:
        has = torch.isfinite(target_z_N) & (target_z_N > cfg.depth_min)
        # Cells without a target get their own depth as one, a zero term: a NaN in an unselected
        # torch.where branch would still turn the gradient into NaN.
        z_t = torch.where(has, target_z_N, cam_N3[:, 2].detach())
        terms_N = terms_N + cfg.triangulation * (cam_N3[:, 2] - z_t).abs() / z_t.clamp(min=cfg.depth_min)
    return terms_N


def reprojection_loss(pred_world_N3: torch.Tensor, pixel_N2: torch.Tensor, w2c_N34: torch.Tensor,
                      K_N33: torch.Tensor, clamp_px: float, cfg: LossConfig = LossConfig(),
                      target_N3: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean loss over the batch, and the per-cell validity mask (bool, N). ``target_N3``: world points of
    triangulated targets (NaN rows: none), used when ``cfg.triangulation`` > 0."""
    cam_N3, err_N, valid_N = _project(pred_world_N3, pixel_N2, w2c_N34, K_N33, cfg)
    target_z_N = None
    if target_N3 is not None and cfg.triangulation > 0:
        target_z_N = _target_depths(target_N3, w2c_N34)[valid_N]
    loss_valid = _valid_terms(cam_N3[valid_N], err_N[valid_N], clamp_px, cfg, target_z_N).sum()
    invalid_N = ~valid_N
    loss_invalid = _invalid_terms(cam_N3[invalid_N], pixel_N2[invalid_N], K_N33[invalid_N], cfg).sum()
    return (loss_valid + loss_invalid) / pred_world_N3.shape[0], valid_N


@torch.no_grad()
def reprojection_loss_per_cell(pred_world_N3: torch.Tensor, pixel_N2: torch.Tensor, w2c_N34: torch.Tensor,
                               K_N33: torch.Tensor, clamp_px: float, cfg: LossConfig = LossConfig()
                               ) -> torch.Tensor:
    """(N,) each cell's term of ``reprojection_loss`` (no gradient): their mean is that loss."""
    cam_N3, err_N, valid_N = _project(pred_world_N3, pixel_N2, w2c_N34, K_N33, cfg)
    loss_N = _valid_terms(cam_N3, err_N, clamp_px, cfg)
    invalid_N = ~valid_N
    if invalid_N.any():
        loss_N[invalid_N] = _invalid_terms(cam_N3[invalid_N], pixel_N2[invalid_N], K_N33[invalid_N], cfg)
    return loss_N
