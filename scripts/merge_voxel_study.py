"""merged.ply of one trained head at several merge voxels, each polished for the same minutes, scored as
`mace splat` scores it (``score_merged``: 4 input and 4 held-out views) before and after the polish.

    python scripts/merge_voxel_study.py MAP.mace DATA SPLAT_DIR MINUTES 1,2,2g,4g out.json

A voxel is in pixel widths at the views' median depth (``voxel_size_m``); a trailing ``g`` grows the kept
Gaussians' scales by that factor, so each covers the voxel it stands for instead of one pixel.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from mace_engine.data import load_capture
from mace_engine.encoders.registry import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.model.mapfile import load_map
from mace_engine.render import Gaussians
from mace_engine.splat.fusion import fuse_views
from mace_engine.splat.merge import merge_views, voxel_size_m
from mace_engine.splat.photos import load_head
from mace_engine.splat.pipeline import SplatJob, mapping_views, score_merged
from mace_engine.splat.polish import PolishConfig, polish_merged
from mace_engine.splat.train import view_gaussians


def main(map_path: str, data: str, head_path: str, minutes: str, voxels: str, out: str) -> None:
    torch.manual_seed(0)
    m = load_map(Path(map_path))
    loc = Localizer(m, encoder_from_info(m.encoder))
    capture = load_capture(data)
    views = mapping_views(loc, capture, SplatJob().max_views)
    head = load_head(Path(head_path), loc.encoder.channels)
    with torch.no_grad():
        parts = [view_gaussians(head, v) for v in views]
    fused = fuse_views(parts, [v.depth_view() for v in views], SplatJob().fusion)
    rows = []
    for spec in voxels.split(","):
        grow, px = spec.endswith("g"), float(spec.rstrip("g"))
        g = merge_views(fused, voxel_size_m(views, px))
        if grow:
            g = Gaussians(g.means_N3, g.quats_N4, g.scales_N3 * px, g.opacities_N, g.sh_NK3)
        before = score_merged(g, views, loc, capture, 4)
        t = time.perf_counter()
        polished, history = polish_merged(g, views, PolishConfig(minutes=float(minutes)))
        rows.append({"voxel_px": px, "grow": grow, "n": len(g.opacities_N), "n_after": len(polished.opacities_N),
                     "steps": len(history), "polish_s": time.perf_counter() - t, "before": before,
                     "after": score_merged(polished, views, loc, capture, 4)})
        print(json.dumps(rows[-1]), flush=True)
        Path(out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main(*sys.argv[1:7])
