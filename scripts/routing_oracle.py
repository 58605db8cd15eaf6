"""How much routing could still buy: every expert localizes every test query once, then routing policies
are scored offline on those results: the gate's choice, Poker (most inliers), an oracle (the expert with the
smallest translation error among those that localize) and gate + fallback (the next N experts in the gate's
order try a query the routed one does not localize; optionally also when the gate's confidence is below C).

    .venv/bin/python scripts/routing_oracle.py MAP.mace DATA [--json per_query.json]

One line per policy: % localized, median cm / deg over all queries (inf for not localized), % within
25 cm / 2 deg, experts run per query (mean).
"""
import argparse
import json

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
p.add_argument("--json", default=None, help="write the per-query, per-expert results here")
args = p.parse_args()

m = load_map(args.map)
enc = encoder_from_info(m.encoder, None)
loc = Localizer(m, enc)
rows = []  # per query: the gate's probabilities and, per expert, inliers / localized / errors (m, deg)
with torch.no_grad():
    for f in load_capture(args.data).split("test"):
        img, K_33 = load_frame_image(f, m.short_side)
        feats = enc(to_tensor(img)[None])[0]
        keep_N, pix = loc.cells(img, *feats.shape[1:])
        _, probs = loc.ranking(feats, keep_N)
        per = []
        for k in range(len(m.experts)):
            r = solve_pnp(pix, loc.expert_points(feats, k).numpy()[keep_N], K_33, img.shape[1], img.shape[0], PnPConfig())
            te, re = pose_errors(f.c2w_44, r.estimate_c2w_44) if r.estimate_c2w_44 is not None else (np.inf, np.inf)
            per.append({"inl": r.inliers, "loc": r.localized, "t": float(te), "r": float(re)})
        rows.append({"probs": probs.tolist(), "per": per})
if args.json:
    json.dump(rows, open(args.json, "w"))


def summarize(pick):
    t, r, n = [], [], []
    for q in rows:
        k, nrun = pick(q)
        e = q["per"][k]
        t.append(e["t"] if e["loc"] else np.inf), r.append(e["r"] if e["loc"] else np.inf), n.append(nrun)
    t, r = 100 * np.array(t), np.array(r)
    return (f"loc {100 * np.mean(np.isfinite(t)):5.1f}  med {np.median(t):5.1f} cm {np.median(r):4.2f} deg  "
            f"in25 {100 * np.mean((t <= 25) & (r <= 2)):4.1f}  experts {np.mean(n):.2f}")


def gate(q):
    return int(np.argmax(q["probs"])), 1


def poker(q):
    return int(np.argmax([e["inl"] for e in q["per"]])), len(q["per"])


def oracle(q):
    return int(np.argmin([e["t"] if e["loc"] else np.inf for e in q["per"]])), 1


def fallback(n, conf=0.0):
    def pick(q):
        order = list(np.argsort(q["probs"])[::-1])
        best, run = order[0], 1
        if q["per"][best]["loc"] and q["probs"][best] >= conf:
            return best, 1
        for k in order[1:1 + n]:
            run += 1
            if q["per"][k]["inl"] > q["per"][best]["inl"]:
                best = k
            if q["per"][best]["loc"] and q["probs"][best] >= conf:
                break
        return best, run
    return pick


print("gate        ", summarize(gate))
print("poker       ", summarize(poker))
print("oracle      ", summarize(oracle))
for n in (1, 3):
    for c in (0, 0.6, 0.8, 0.9):
        print(f"fallback {n} conf {c}", summarize(fallback(n, c)))
