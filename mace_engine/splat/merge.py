"""One scene from per-view Gaussians: near-transparent ones dropped, then one Gaussian per voxel (the most
opaque), the voxel edge being ``voxel_px`` pixel footprints at the scene's median depth. Neighbouring
mapping views see the same surfaces, so without this the scene holds each surface once per view."""
from __future__ import annotations

import numpy as np
import torch

from export.splats import SplatSet
from mace_engine.render import Gaussians
from mace_engine.render.gaussians import select

MERGED_FILE = "merged.ply"  # a merged set's file: in `mace splat`'s folder, and beside a run's photo splats


def to_splat_set(g: Gaussians, meta: dict | None = None) -> SplatSet:
    return SplatSet(g.means_N3.detach().numpy(), g.quats_N4.detach().numpy(), g.scales_N3.detach().numpy(),
                    g.opacities_N.detach().clamp(0, 1).numpy(), g.sh_NK3.detach().numpy(), dict(meta or {}))


def from_splat_set(s: SplatSet) -> Gaussians:
    """``to_splat_set``'s inverse: a splat file's arrays as float32 tensors (e.g. to render a file)."""
    return Gaussians(*(torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)
                       for x in (s.positions_N3, s.rotations_N4, s.scales_N3, s.opacities_N, s.sh_NK3)))


def concat_gaussians(parts: list[Gaussians]) -> Gaussians:
    return Gaussians(*(torch.cat(x) for x in zip(*[(p.means_N3, p.quats_N4, p.scales_N3, p.opacities_N, p.sh_NK3)
                                                     for p in parts])))


def voxel_size_m(views, voxel_px: float) -> float:
    """Edge of a merge voxel in world units: ``voxel_px`` pixel footprints at the views' median depth
    (median over the views of each view's median depth; the focal of the first view, in pixels)."""
    median_depth = float(torch.median(torch.stack([v.depth_HW.median() for v in views])))
    return voxel_px * median_depth / float(views[0].K_33[0, 0])


def merge_views(parts: list[Gaussians], voxel_m: float, min_opacity: float = 0.05) -> Gaussians:
    g = concat_gaussians([Gaussians(*(t.detach() for t in (p.means_N3, p.quats_N4, p.scales_N3, p.opacities_N,
                                                            p.sh_NK3))) for p in parts])
    g = select(g, g.opacities_N >= min_opacity)
    cells = torch.floor(g.means_N3 / voxel_m).long().numpy()
    order = np.argsort(-g.opacities_N.numpy(), kind="stable")  # most opaque first: np.unique keeps the first
    _, first = np.unique(cells[order], axis=0, return_index=True)
    return select(g, torch.as_tensor(np.sort(order[first])))
