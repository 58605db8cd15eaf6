"""Test-time densification, an experiment (not in the engine): each test query is also encoded shifted by
half a stride (4 px) so its cells fall between the unshifted ones; the routed expert's matches of 1, 2 or 4
such grids go into one PnP (default PnPConfig).

    .venv/bin/python scripts/dense_query.py MAP.mace DATA

One line per grid count: % localized, median cm / deg (inf for not localized), % within 25 cm / 2 deg.
"""
import sys, json, numpy as np, torch
from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.metrics import pose_errors
from mace_engine.localize.pnp import PnPConfig, solve_pnp
from mace_engine.model.mapfile import load_map
from mace_engine.train.buffer import to_tensor
m = load_map(sys.argv[1]); enc = encoder_from_info(m.encoder, None); loc = Localizer(m, enc)
tests = load_capture(sys.argv[2]).split("test")
shift_sets = {"1x": [(0, 0)], "2x": [(0, 0), (4, 4)], "4x": [(0, 0), (4, 0), (0, 4), (4, 4)]}
res = {k: [] for k in shift_sets}
with torch.no_grad():
    for f in tests:
        img, K = load_frame_image(f, m.short_side)
        H, W = img.shape[:2]
        feats = enc(to_tensor(img)[None])[0]
        keep, _ = loc.cells(img, *feats.shape[1:])
        k = loc.route(feats, keep)[0]
        cache = {}
        for sx, sy in shift_sets["4x"]:
            sub = np.ascontiguousarray(img[sy:, sx:])
            fs = enc(to_tensor(sub)[None])[0]
            kp, pix = loc.cells(sub, *fs.shape[1:])
            pts = loc.expert_points(fs, k).numpy()[kp]
            cache[(sx, sy)] = (pix + np.array([sx, sy], dtype=np.float32), pts)
        for name, shifts in shift_sets.items():
            pix = np.concatenate([cache[s][0] for s in shifts]); pts = np.concatenate([cache[s][1] for s in shifts])
            r = solve_pnp(pix, pts, K, W, H, PnPConfig())
            # the guard's inlier ratio is over all pooled cells, so it asks the same share of them
            te, re = pose_errors(f.c2w_44, r.estimate_c2w_44) if r.estimate_c2w_44 is not None else (np.inf, np.inf)
            res[name].append((r.localized, te * 100, re))
for name, rows in res.items():
    a = np.array(rows, dtype=float); ok = a[:, 0] > 0
    t = np.where(ok, a[:, 1], np.inf); r = np.where(ok, a[:, 2], np.inf)
    print(f"{name}: loc {100*ok.mean():.1f}% med {np.median(t):.1f} cm / {np.median(r):.2f} deg  in25 {100*np.mean((t<=25)&(r<=2)):.1f}%  unguarded {np.median(a[:,1]):.1f} cm", flush=True)
