"""Fusing views' Gaussians by who sees a surface best. Each view puts one Gaussian per pixel on the
surface it sees, at its own depths, and neighbouring views' depths disagree by a few per cent: merged as
they are, a surface is held once per view in layers, and whichever layer is in front shows, from
whichever view it came (measured in the results log, "What limits merged.ply"). Here a view's Gaussian
is dropped where another view sees the same surface with a finer pixel: the point projects inside that
view, within ``tolerance`` (relative) of its depth there, and lies closer to it. The surface is then held
by one view in most places: 2.5-3x fewer Gaussians on real captures, for the same picture or a slightly
better one (+0.3-0.7 dB).

Poses are camera-to-world, OpenCV axes (x right, y down, z forward); depths are camera-frame z per pixel;
K in pixels at the depth map's resolution."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from mace_engine.render import Gaussians
from mace_engine.splat.merge import select
from mace_engine.splat.views import ViewDepth, nearest_poses


@dataclass(frozen=True)
class FusionConfig:
    #: relative depth within which a point counts as on the surface another view sees (0: no fusion)
    tolerance: float = 0.05
    #: the views checked for each view: its nearest by position and direction (``nearest_poses``)
    neighbours: int = 8


def seen_better_elsewhere(means_N3: torch.Tensor, j: int, views: list[ViewDepth], cfg: FusionConfig) -> torch.Tensor:
    """(N,) bool: which of view ``j``'s Gaussians (world-frame centres) another view of ``views`` sees with
    a finer pixel on the same surface. Ties go to the earlier view, so two identical views keep one copy."""
    drop_N = torch.zeros(len(means_N3), dtype=torch.bool)
    if cfg.tolerance <= 0:
        return drop_N
    own = views[j]
    R, t = own.c2w_44[:3, :3], own.c2w_44[:3, 3]
    width_own_N = ((means_N3 - t) @ R)[:, 2] / own.K_33[0, 0]  # pixel width at the point, in view j
    for i in nearest_poses(own.c2w_44.numpy(), [v.c2w_44.numpy() for v in views], cfg.neighbours + 1):
        if i == j:
            continue
        v = views[i]
        cam_N3 = (means_N3 - v.c2w_44[:3, 3]) @ v.c2w_44[:3, :3]  # world -> camera i: R^T (X - t)
        z_N = cam_N3[:, 2]
        H, W = v.depth_HW.shape
        z_safe = z_N.clamp_min(1e-9)
        u_N = torch.round(cam_N3[:, 0] / z_safe * v.K_33[0, 0] + v.K_33[0, 2]).long()
        w_N = torch.round(cam_N3[:, 1] / z_safe * v.K_33[1, 1] + v.K_33[1, 2]).long()
        inside_N = (z_N > 0) & (u_N >= 0) & (u_N < W) & (w_N >= 0) & (w_N < H)
        surface_N = torch.zeros_like(z_N)
        surface_N[inside_N] = v.depth_HW[w_N[inside_N], u_N[inside_N]]
        on_surface_N = inside_N & ((z_N - surface_N).abs() < cfg.tolerance * surface_N)
        width_N = z_N / v.K_33[0, 0]
        finer_N = (width_N < width_own_N) | ((width_N == width_own_N) & (i < j))
        drop_N |= on_surface_N & finer_N
    return drop_N


def fuse_views(parts: list[Gaussians], views: list[ViewDepth], cfg: FusionConfig = FusionConfig()) -> list[Gaussians]:
    """``parts[j]``: view ``j``'s Gaussians; each returned without those another view sees better (``parts``
    itself when fusion is off: nothing to drop, nothing to copy)."""
    if cfg.tolerance <= 0:
        return parts
    return [select(g, ~seen_better_elsewhere(g.means_N3.detach(), j, views, cfg)) for j, g in enumerate(parts)]
