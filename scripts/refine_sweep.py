"""Variants of the final pose refinement on a finished map: each test query is encoded, routed and its
expert's scene coordinates predicted once, RANSAC (10 px) runs once, then the refinement after it is
varied: its threshold, only the cells within a predicted camera-frame depth band, or a second pass.
No retraining: it asks whether the last step of the pose solver leaves accuracy on the table.

    .venv/bin/python scripts/refine_sweep.py MAP.mace DATA

One line per variant: % localized, % within 25 cm / 2 deg, median cm / deg (not localized = inf).
"""
import argparse
import logging

import numpy as np
import torch

from export.conventions import project_points
from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.metrics import pose_errors
from mace_engine.localize.pnp import PnPConfig, refine_tight, pinhole_camera, solve_pnp
from mace_engine.model.mapfile import load_map
from mace_engine.train.buffer import to_tensor

p = argparse.ArgumentParser()
p.add_argument("map")
p.add_argument("data")
args = p.parse_args()
logging.basicConfig(level=logging.WARNING)
m = load_map(args.map)
enc = encoder_from_info(m.encoder, None)
loc = Localizer(m, enc)

queries = []  # (true c2w, W, H, K, kept cells' pixels, their points, RANSAC's result without refinement)
with torch.no_grad():
    for f in load_capture(args.data).split("test"):
        img, K_33 = load_frame_image(f, m.short_side)
        feats = enc(to_tensor(img)[None])[0]
        keep_N, pix_M2 = loc.cells(img, *feats.shape[1:])
        pts_M3 = loc.expert_points(feats, loc.route(feats, keep_N)[0]).numpy()[keep_N]
        W, H = img.shape[1], img.shape[0]
        queries.append((f.c2w_44, W, H, K_33, pix_M2, pts_M3, solve_pnp(pix_M2, pts_M3, K_33, W, H, PnPConfig(refine_px=0))))


def score(name, refine):
    """``refine(pixels, points, depths under RANSAC's pose, c2w, K, camera) -> c2w``."""
    t, r = [], []
    for c2w_true, W, H, K_33, pix, pts, res in queries:
        if res.estimate_c2w_44 is None or not res.localized:
            t.append(np.inf), r.append(np.inf)
            continue
        _, z_M = project_points(K_33, res.estimate_c2w_44, pts)
        te, re = pose_errors(c2w_true, refine(pix, pts, z_M, res.estimate_c2w_44, K_33, pinhole_camera(K_33, W, H)))
        t.append(te), r.append(re)
    t, r = np.array(t), np.array(r)
    print(f"{name:34s} loc {100 * np.isfinite(t).mean():5.1f}%  25cm/2deg {100 * np.mean((t <= .25) & (r <= 2)):5.1f}%  "
          f"median {100 * np.median(t):6.1f} cm / {np.median(r):.2f} deg", flush=True)


score("no refinement", lambda pix, pts, z, c2w, K, cam: c2w)
for px in (3, 4, 5, 6, 7):
    score(f"refine {px} px" + (" (the engine's)" if px == 5 else ""),
          lambda pix, pts, z, c2w, K, cam, px=px: refine_tight(pix, pts, c2w, K, cam, px, 50))
for lo, hi in ((0, 15), (0, 25), (0, 40), (3, np.inf), (5, np.inf), (8, np.inf)):
    score(f"refine 5 px, cells at {lo}-{hi} m", lambda pix, pts, z, c2w, K, cam, lo=lo, hi=hi:
          refine_tight(pix[(z >= lo) & (z <= hi)], pts[(z >= lo) & (z <= hi)], c2w, K, cam, 5.0, 50))
score("refine 5 px, then 3 px", lambda pix, pts, z, c2w, K, cam:
      refine_tight(pix, pts, refine_tight(pix, pts, c2w, K, cam, 5.0, 50), K, cam, 3.0, 50))
z_all = np.concatenate([project_points(q[3], q[6].estimate_c2w_44, q[5])[1] for q in queries if q[6].estimate_c2w_44 is not None])
bins = [0, 3, 5, 10, 20, 40, np.inf]
print("cells per predicted depth bin (m):", {f"{a}-{b}": round(float(v), 3) for a, b, v in
                                             zip(bins[:-1], bins[1:], np.histogram(z_all, bins)[0] / len(z_all))})
