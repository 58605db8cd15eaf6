"""merged.ply of one trained head at several fusion tolerances, scored as `mace splat` scores it
(``score_merged``: 4 input and 4 held-out views), so the rows compare the same Gaussians.

    python scripts/splat_fusion.py MAP.mace DATA SPLAT_DIR out.json 0,0.02,0.05,0.1
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from mace_engine.data import load_capture
from mace_engine.model.mapfile import load_map
from mace_engine.encoders.registry import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.splat.head import head_from_state_dict, HEAD_FILE
from mace_engine.splat.pipeline import mapping_views, score_merged
from mace_engine.splat.train import view_gaussians
from mace_engine.splat.merge import merge_views, voxel_size_m
from mace_engine.splat.fusion import FusionConfig, fuse_views
torch.set_grad_enabled(False)
mp, data, hd = sys.argv[1:4]
m = load_map(Path(mp)); loc = Localizer(m, encoder_from_info(m.encoder, None))
cap = load_capture(Path(data))
views = mapping_views(loc, cap, 128)
head = head_from_state_dict(torch.load(Path(hd) / HEAD_FILE, weights_only=True))
parts = [view_gaussians(head, v) for v in views]
vox = voxel_size_m(views, 1.0)
out = {}  # tolerance -> merged Gaussians, fusion time (s), merged.ply's scores
for tol in [float(x) for x in sys.argv[5].split(",")]:
    t = time.perf_counter()
    fused = fuse_views(parts, [v.depth_view() for v in views], FusionConfig(tolerance=tol))
    t_f = time.perf_counter() - t
    g = merge_views(fused, vox)
    s = score_merged(g, views, loc, cap, 4)
    out[tol] = {"gaussians": len(g.opacities_N), "fuse_s": t_f, **s}
    print(tol, len(g.opacities_N), f"fuse {t_f:.1f} s", {k: (round(v["psnr"], 2), round(v["ssim"], 3)) for k, v in s.items()}, flush=True)
json.dump(out, open(sys.argv[4], "w"), indent=1)
