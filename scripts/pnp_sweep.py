"""RANSAC / not-localized guard sweep on a finished map: each test query is encoded and routed once, its
expert's scene coordinates predicted once (the gate's expert, or every expert for Poker), then PnP runs
under each PnPConfig of the sweep. No retraining: it isolates what the pose solver and the guard cost.

    .venv/bin/python scripts/pnp_sweep.py MAP.mace DATA [--routing gate|all] [--px 4,6,8,10,14] [--ratio 0.3]

One line per configuration: % localized, % within 25 cm / 2 deg and 10 cm / 5 deg, medians (cm / deg) over
all queries (inf for not localized) and over RANSAC's poses before the guard.
"""
import argparse
import logging
from dataclasses import replace

import numpy as np
import torch

from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.metrics import pose_errors
from mace_engine.localize.pnp import PnPConfig, solve_pnp
from mace_engine.model.mapfile import load_map
from mace_engine.train.buffer import to_tensor

p = argparse.ArgumentParser()
p.add_argument("map")
p.add_argument("data")
p.add_argument("--routing", default="gate", choices=("gate", "all"))
p.add_argument("--px", default="4,6,8,10,14", help="RANSAC inlier thresholds (pixels at working resolution)")
p.add_argument("--ratio", default="0.3", help="min inlier ratios of the guard (comma list)")
args = p.parse_args()
logging.basicConfig(level=logging.INFO)

m = load_map(args.map)
enc = encoder_from_info(m.encoder, None)
loc = Localizer(m, enc)
tests = load_capture(args.data).split("test")
K = len(m.experts)
experts = range(K) if args.routing == "all" else None

# Per query: the kept cells' pixels and, per expert tried, their scene coordinates (world frame).
queries = []
with torch.no_grad():
    for f in tests:
        img, K_33 = load_frame_image(f, m.short_side)
        feats = enc(to_tensor(img)[None])[0]
        keep_N, pix_M2 = loc.cells(img, *feats.shape[1:])
        ks = list(experts) if experts is not None else [loc.route(feats, keep_N if loc.gate else None)[0]]
        pts = {k: loc.expert_points(feats, k).numpy()[keep_N] for k in ks}
        queries.append((f, img.shape[1], img.shape[0], K_33, pix_M2, pts))


def med(x):
    return float(np.median(x))


for ratio in (float(r) for r in args.ratio.split(",")):
    for px in (float(t) for t in args.px.split(",")):
        cfg = replace(PnPConfig(), reproj_px=px, min_inlier_ratio=ratio)
        t, r, tu, ru = [], [], [], []
        for f, W, H, K_33, pix, pts in queries:
            best = None
            for k, p3 in pts.items():
                res = solve_pnp(pix, p3, K_33, W, H, cfg)
                if best is None or res.inliers > best.inliers:
                    best = res
            te, re = pose_errors(f.c2w_44, best.estimate_c2w_44) if best.estimate_c2w_44 is not None else (np.inf, np.inf)
            tu.append(te), ru.append(re)
            t.append(te if best.localized else np.inf), r.append(re if best.localized else np.inf)
        t, r = np.array(t), np.array(r)
        print(f"px {px:5.1f} ratio {ratio:.2f}: loc {100 * np.mean(np.isfinite(t)):5.1f}%  "
              f"25cm/2deg {100 * np.mean((t <= .25) & (r <= 2)):5.1f}%  10cm/5deg {100 * np.mean((t <= .10) & (r <= 5)):5.1f}%  "
              f"median {100 * med(t):7.1f} cm / {med(r):5.2f} deg  unguarded {100 * med(tu):7.1f} cm / {med(ru):5.2f} deg",
              flush=True)
