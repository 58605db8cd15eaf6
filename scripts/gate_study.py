"""Offline gate study on a K-expert map (the gates it trains embed with per-channel mean and std, the embedding
before the visual words; scripts/gate_embedding_study.py compares embeddings): every test query is localized by every expert once, then gates
trained on the mapping images only, on a buffer's augmented views only, or on both (what build_map does
since GateTrainConfig.augmented_views) are scored on those same results: how often the gate picks Poker's
expert, and the routed pose errors.

    .venv/bin/python scripts/gate_study.py MAP.mace DATA [--query-scale 1.0] [--buffer-cells N]
        [--buffer-seed 1] [--iterations 1800,6000] [--seeds 1]

``--buffer-seed``: the map's own seed (0 by default) rebuilds the very buffer the pipeline trained on; 1
(the default, as in docs/results/gate_study_town_w256.txt) a fresh one. ``--seeds N`` > 1 also trains the
frames + views gate from N initialisations per iteration count, and continues the map's own gate for
half the steps from N seeds (the spread of one gate training).
"""
import argparse
import logging
import time

import numpy as np
import torch
from dataclasses import replace
from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.metrics import pose_errors
from mace_engine.model.mapfile import load_map
from mace_engine.model.gate import Gate, GateConfig, embed, gate_from_state_dict
from mace_engine.train.buffer import BufferConfig, build_buffer, to_tensor
from mace_engine.train.augment import AugmentConfig
from mace_engine.train.balance import Balancer, BalanceConfig
from mace_engine.train.gate_targets import expert_losses
from mace_engine.train.gate_training import (GateTrainConfig, image_embeddings, rows_per_frame, rows_per_view,
                                             train_gate, view_embeddings)

ap = argparse.ArgumentParser()
ap.add_argument("map")
ap.add_argument("data")
ap.add_argument("--query-scale", type=float, default=1.0)
ap.add_argument("--buffer-cells", type=int, default=None, help="default: the map's buffer size")
ap.add_argument("--buffer-seed", type=int, default=1)
ap.add_argument("--iterations", default="1800,6000")
ap.add_argument("--seeds", type=int, default=1)
args = ap.parse_args()
logging.basicConfig(level=logging.INFO)
scale = args.query_scale
m = load_map(args.map); enc = encoder_from_info(m.encoder, None)
cap = load_capture(args.data)
frames, tests = cap.split("train"), cap.split("test")
K = len(m.experts)
loc = Localizer(m, enc)
t0 = time.time()
# 1. every query x every expert
Q = len(tests)
inl = np.zeros((Q, K)); te = np.full((Q, K), np.inf); re = np.full((Q, K), np.inf); locd = np.zeros((Q, K), bool)
qemb, qemb_map = [], []  # mean/std (the gates this study trains), the map's own gate's input
for i, f in enumerate(tests):
    img, Kq = load_frame_image(f, int(round(m.short_side * scale)))
    feats = enc(to_tensor(img)[None])[0]
    cells = loc.cells(img, *feats.shape[1:])
    qemb.append(embed(feats, torch.from_numpy(cells[0])))
    qemb_map.append(loc.gate.embed(feats, torch.from_numpy(cells[0])))
    for k in range(K):
        r = loc.solve(img, Kq, feats, k, cells=cells)
        inl[i, k] = r.inliers; locd[i, k] = r.localized
        if r.localized:
            te[i, k], re[i, k] = pose_errors(f.c2w_44, r.c2w_44)
qemb = torch.stack(qemb)
print(f"queries x experts: {time.time()-t0:.0f} s", flush=True)
poker = inl.argmax(1)

def score(name, k_Q):
    t, r = te[np.arange(Q), k_Q], re[np.arange(Q), k_Q]
    print(f"{name:28s} agree-with-Poker {100*np.mean(k_Q==poker):5.1f}%  loc {100*np.mean(np.isfinite(t)):5.1f}%  "
          f"median {100*np.median(t):6.1f} cm / {np.median(r):.2f} deg  25cm/2deg {100*np.mean((t<.25)&(r<2)):5.1f}%  "
          f"usage {np.bincount(k_Q, minlength=K).tolist()}", flush=True)

score("Poker (most inliers)", poker)
score("oracle (least t error)", np.argmin(np.where(np.isfinite(te), te, 1e9), 1))
g0 = gate_from_state_dict(m.gate["state_dict"])
score("map's gate", g0.route(torch.stack(qemb_map))[0].numpy())
# 2. training data: frames (as build_map) and augmented views from a fresh buffer
bcfg = m.config["map"]["buffer"]
bcfg = BufferConfig(**{**bcfg, "augment": AugmentConfig(**bcfg["augment"])})
if args.buffer_cells:
    bcfg = replace(bcfg, size=args.buffer_cells)
t0 = time.time()
torch.manual_seed(args.buffer_seed)  # the buffer's cell order draws from torch's global generator
buf = build_buffer(enc, frames, bcfg, seed=args.buffer_seed)
print(f"buffer {time.time()-t0:.0f} s, {len(buf.w2c_V34)} views", flush=True)
emb_F = image_embeddings(enc, frames, m.short_side, bcfg.min_cell_std)
rows_F = rows_per_frame(buf, len(frames))
gcfg = GateTrainConfig()
balance = BalanceConfig.of_gate(m.gate)  # fresh gates balance as the map's did
loss_F = expert_losses(m.experts, buf, rows_F, gcfg.target_clamp_px, gcfg.cells_per_image, 0)
rows_V = rows_per_view(buf)
emb_V, idx = view_embeddings(buf, rows_V)
rows_V = [rows_V[v] for v in idx.tolist()]
t0 = time.time()
loss_V = expert_losses(m.experts, buf, rows_V, gcfg.target_clamp_px, gcfg.cells_per_image, 0)
print(f"view targets {time.time()-t0:.0f} s", flush=True)
tF, tV = loss_F.argmin(1), loss_V.argmin(1)
print("targets: frames", np.bincount(tF.numpy(), minlength=K).tolist(), "views", np.bincount(tV.numpy(), minlength=K).tolist())
iterations = [int(v) for v in args.iterations.split(",")]


def fresh_gate(E, T, its, seed):
    torch.manual_seed(seed)
    g = Gate(GateConfig(channels=E.shape[1] // 2, experts=K))
    train_gate(g, E, T, replace(gcfg, iterations=its, seed=seed), Balancer.toward(g.bias_K, balance, T), balance.tau)
    return g


for name, E, T in [("frames", emb_F, tF), ("views", emb_V, tV), ("frames+views", torch.cat([emb_F, emb_V]), torch.cat([tF, tV]))]:
    for it in iterations:
        score(f"gate on {name} ({it} its)", fresh_gate(E, T, it, 0).route(qemb)[0].numpy())
if args.seeds > 1:
    E, T = torch.cat([emb_F, emb_V]), torch.cat([tF, tV])
    for it in iterations:
        for seed in range(args.seeds):
            score(f"frames+views {it} its, seed {seed}", fresh_gate(E, T, it, seed).route(qemb)[0].numpy())
    for seed in range(args.seeds if g0.cfg.words == 0 else 0):  # continuing a VLAD gate needs VLAD samples
        g = gate_from_state_dict(m.gate["state_dict"])
        train_gate(g, E, T, replace(gcfg, iterations=gcfg.iterations // 2, seed=seed),
                   Balancer.toward(g.bias_K, balance, T), balance.tau)
        score(f"map's gate + {gcfg.iterations // 2} its, seed {seed}", g.route(qemb)[0].numpy())
