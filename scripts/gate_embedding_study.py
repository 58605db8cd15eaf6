"""Which image embedding should the gate route on? Offline, on a K-expert map with landmarks: every test
query is localized by every expert once *with the keypoint refinement* (what decides a query now), then
gates on several embeddings of the same frozen encoder features, trained on the same mapping images and
augmented views toward the same targets, are scored on those results.

    .venv/bin/python scripts/gate_embedding_study.py MAP.mace DATA [--buffer-cells 500000] [--words 32,64]
        [--seeds 3] [--ensemble N] [--knn 1,5] [--knn-dims 256] [--map-words] [--kinds meanstd,bow,vlad,meanstd+bow] [--cache per_query.npz]
        [--vote-powers 0,1,2,4,8,16] [--map-only]

Embeddings: ``meanstd`` (the map's: per-channel mean and std of the textured cells), ``bow-W`` (soft
histogram of the cells over W visual words, the engine's spherical k-means of the buffer's features;
Hellinger-normalised), ``vlad-W`` (the engine's VLAD on those words, as ``GateTrainConfig.words`` = W), ``meanstd+bow-W``; and, on
each of them, ``knn-k`` (``--knn 1,5``; no network: the similarity-weighted vote of the targets of the k mapping images or
views nearest the query by cosine of that embedding).
``--ensemble N``: also the gates of each N consecutive seeds together (mean of their probabilities);
``--map-words``: the map's own codebook (VLAD, BoW and mean/std+BoW alike, where W matches) instead of one
from this script's buffer.
The map's own gate is also scored with its ALF-LB bias halved and removed (argmax of z + s b, s = 0.5, 0), and,
where it has a retrieval memory (``--gate-knn``), with the vote raised to each of ``--vote-powers``
(``Gate.set_vote_power``: 0 = the MLP alone). ``--map-only``: stop there (no fresh gates).
One line per gate: % of queries routed to an expert that localizes them, % within 25 cm / 2 deg, median
cm / deg (inf for not localized), agreement with Poker's choice, routing accuracy as the bench measures it.
"""
import argparse
import logging
import os
import time
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F

from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import encoder_from_info
from mace_engine.encoders.texture import textured_cells
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.metrics import pose_errors
from mace_engine.model.gate import Gate, GateConfig, gate_from_state_dict
from mace_engine.model.mapfile import load_map
from mace_engine.model.visual_words import visual_words, vlad
from mace_engine.train.augment import AugmentConfig
from mace_engine.train.balance import Balancer, BalanceConfig
from mace_engine.train.buffer import BufferConfig, build_buffer, to_tensor
from mace_engine.train.gate_targets import expert_losses
from mace_engine.train.gate_training import GateTrainConfig, rows_per_frame, rows_per_view, train_gate
from mace_engine.train.partition import nearest_camera

ap = argparse.ArgumentParser()
ap.add_argument("map")
ap.add_argument("data")
ap.add_argument("--buffer-cells", type=int, default=500000)
ap.add_argument("--words", default="32,64")
ap.add_argument("--seeds", type=int, default=3)
ap.add_argument("--kinds", default="meanstd,bow,vlad,meanstd+bow")
ap.add_argument("--map-words", action="store_true", help="the map's own words for every W-word embedding (bow, vlad, meanstd+bow) where W matches")
ap.add_argument("--ensemble", type=int, default=0, help="also score the mean probability of each N seeds' gates")
ap.add_argument("--knn", default="1", help="comma list of k: also route each query by its k nearest training samples' targets (cosine)")
ap.add_argument("--knn-dims", default="", help="comma list of d: also the knn routes on a d-dim PCA of the embedding")
ap.add_argument("--vote-powers", default="0,1,2,4,8,16", help="a map gate's memory: score its routing at each vote power")
ap.add_argument("--map-only", action="store_true", help="score the map's own gate only (no fresh gates)")
ap.add_argument("--cache", default=None, help="per-query, per-expert results: reused when the file exists")
args = ap.parse_args()
logging.basicConfig(level=logging.WARNING)
torch.set_grad_enabled(False)

m = load_map(args.map)
enc = encoder_from_info(m.encoder, None)
cap = load_capture(args.data)
frames, tests = cap.split("train"), cap.split("test")
K, Q = len(m.experts), len(tests)
loc = Localizer(m, enc)
min_std = float(m.config["map"]["buffer"]["min_cell_std"])


def cell_feats(img):
    """(N, C) float32 features of the textured cells, as the localizer keeps them."""
    feats = enc(to_tensor(img)[None])[0]
    keep = textured_cells(img, enc.cell_offset_px, min_std).reshape(-1)
    f = feats.reshape(feats.shape[0], -1).float()
    return feats, (f[:, keep] if int(keep.sum()) >= 8 else f).T.contiguous()


# 1. every query x every expert, refined
t0 = time.time()
qfeat = []
if args.cache and os.path.exists(args.cache):
    z = np.load(args.cache)
    te, re, inl = z["te"], z["re"], z["inl"]
    for f in tests:
        qfeat.append(cell_feats(load_frame_image(f, m.short_side)[0])[1])
else:
    te, re, inl = np.full((Q, K), np.inf), np.full((Q, K), np.inf), np.zeros((Q, K))
    for i, f in enumerate(tests):
        img, Kq = load_frame_image(f, m.short_side)
        feats, fq = cell_feats(img)
        qfeat.append(fq)
        cells = loc.cells(img, *feats.shape[1:])
        loc._kps = None
        for k in range(K):
            r = loc.solve(img, Kq, feats, k, cells=cells)
            inl[i, k] = r.inliers
            r, _ = loc._refined(img, Kq, r)
            if r.localized:
                te[i, k], re[i, k] = pose_errors(f.c2w_44, r.c2w_44)
    if args.cache:
        np.savez(args.cache, te=te, re=re, inl=inl)
print(f"queries x experts: {time.time() - t0:.0f} s", flush=True)
ok_QK = (te < 0.25) & (re < 2.0)
poker = inl.argmax(1)
# the routing accuracy: the expert of the region holding the query's nearest mapping camera, or one with
# at least its inliers (bench.localization.routing_accuracy, on the unrefined inlier counts above)
cams = m.scene["mapping_cameras"]
near_Q, _ = nearest_camera(np.array([np.array(c["c2w"])[:3, 3] for c in cams]),
                           np.array([f.c2w_44[:3, 3] for f in tests]))
want_Q = np.array([c["cluster"] for c in cams])[near_Q]


def score(name, k_Q, quiet=False):
    """Share of the queries within 25 cm / 2 deg on the experts ``k_Q``; prints the line unless ``quiet``."""
    a = np.arange(Q)
    share = float(np.mean(ok_QK[a, k_Q]))
    if quiet:
        return share
    t, r = te[a, k_Q], re[a, k_Q]
    routing = np.mean((k_Q == want_Q) | (inl[a, k_Q] >= inl[a, want_Q]))
    print(f"{name:34s} loc {100 * np.mean(np.isfinite(t)):5.1f}%  25cm/2deg {100 * np.mean(ok_QK[a, k_Q]):5.1f}%  "
          f"median {100 * np.median(t):5.2f} cm / {np.median(r):.3f} deg  agree-Poker {100 * np.mean(k_Q == poker):5.1f}%  "
          f"routing {100 * routing:5.1f}%  "
          f"usage {np.bincount(k_Q, minlength=K).tolist()}", flush=True)
    return share


print(f"some expert within 25 cm / 2 deg: {100 * ok_QK.any(1).mean():.1f}%")
score("Poker (most inliers)", poker)
map_gate = gate_from_state_dict(m.gate["state_dict"])  # on its own embedding (mean/std or VLAD)
map_emb = torch.stack([map_gate.embed(f.T) for f in qfeat])
map_z = map_gate(map_emb)
print(f"map's gate bias {[round(float(b), 2) for b in map_gate.bias_K]}")
if map_gate.cfg.memory:  # a gate with a retrieval memory (--gate-knn): also the same gate without it
    score(f"map's gate (memory, knn {map_gate.cfg.knn}, power {map_gate.cfg.vote_power:g})",
          map_gate.probs(map_emb).argmax(1).numpy())
    mapped_power = map_gate.cfg.vote_power
    for power in [float(v) for v in args.vote_powers.split(",") if v]:
        map_gate.set_vote_power(power)
        score(f"map's gate, vote power {power:g}", map_gate.probs(map_emb).argmax(1).numpy())
    map_gate.set_vote_power(mapped_power)
for s in (1.0, 0.5, 0.0):  # how much of its routing the ALF-LB bias decides (docs/results/LOG.md, "The large town")
    score("map's gate" + (" w/o memory" if map_gate.cfg.memory else "") + ("" if s == 1 else f", z + {s:g} b"),
          (map_z + s * map_gate.bias_K).argmax(1).numpy())
if args.map_only:
    raise SystemExit(0)

# 2. training samples: the mapping images and the buffer's augmented views, targets as build_map makes them
bcfg = m.config["map"]["buffer"]
bcfg = replace(BufferConfig(**{**bcfg, "augment": AugmentConfig(**bcfg["augment"])}), size=args.buffer_cells)
t0 = time.time()
buf = build_buffer(enc, frames, bcfg, seed=m.config["map"]["seed"])
gcfg = GateTrainConfig()
balance = BalanceConfig.of_gate(m.gate)  # fresh gates balance as the map's did
rows_F, rows_V = rows_per_frame(buf, len(frames)), rows_per_view(buf)
rows_V = [r for r in rows_V if len(r) >= 8]
tF = expert_losses(m.experts, buf, rows_F, gcfg.target_clamp_px, gcfg.cells_per_image, 0).argmin(1)
tV = expert_losses(m.experts, buf, rows_V, gcfg.target_clamp_px, gcfg.cells_per_image, 0).argmin(1)
ffeat = [cell_feats(load_frame_image(f, m.short_side)[0])[1] for f in frames]
vfeat = [buf.feats_NC[r].float() for r in rows_V]
train_feats, T = ffeat + vfeat, torch.cat([tF, tV])
print(f"training samples: {len(ffeat)} images + {len(vfeat)} views, {time.time() - t0:.0f} s", flush=True)


def bow(f_NC, words_WC, temp=0.05):
    a = torch.softmax(F.normalize(f_NC, dim=1) @ words_WC.T / temp, dim=1)
    return a.mean(0).sqrt()


def meanstd(f_NC):
    return torch.cat([f_NC.mean(0), f_NC.std(0)])


def fit(E, T, seed):
    torch.manual_seed(seed)
    D = E.shape[1] + E.shape[1] % 2
    E = F.pad(E, (0, D - E.shape[1]))
    g = Gate(GateConfig(channels=D // 2, experts=K))
    with torch.enable_grad():
        train_gate(g, E, T, replace(gcfg, seed=seed), Balancer.toward(g.bias_K, balance, T), balance.tau)
    return lambda Eq: g.probs(F.pad(Eq, (0, D - Eq.shape[1]))).numpy()  # (Q, K) softmax of z + b


embeddings = {"meanstd": meanstd}
for W in [int(w) for w in args.words.split(",")]:
    words = visual_words(buf.feats_NC, W, seed=0)  # the engine's codebook and VLAD
    if args.map_words and map_gate.words_WC is not None and len(map_gate.words_WC) == W:
        words = map_gate.words_WC  # the map's own codebook (from its mapping buffer)
    embeddings[f"bow-{W}"] = lambda f, w=words: bow(f, w)
    embeddings[f"vlad-{W}"] = lambda f, w=words: vlad(f, w)
    embeddings[f"meanstd+bow-{W}"] = lambda f, w=words: torch.cat([meanstd(f), bow(f, w)])
kinds = args.kinds.split(",")
for name, fn in embeddings.items():
    if name.rsplit("-", 1)[0] not in kinds:
        continue
    E, Eq = torch.stack([fn(f) for f in train_feats]), torch.stack([fn(f) for f in qfeat])
    probs = [fit(E, T, s)(Eq) for s in range(args.seeds)]
    shares = [score(f"{name} seed {s}", p.argmax(1)) for s, p in enumerate(probs)]
    print(f"== {name}: mean within 25 cm / 2 deg {100 * np.mean(shares):.1f}%", flush=True)
    if args.ensemble > 1:  # the mean probability of consecutive seeds' gates
        groups = [probs[i:i + args.ensemble] for i in range(0, len(probs) - args.ensemble + 1, args.ensemble)]
        shares = [score(f"{name} ensemble {i}", np.mean(g, axis=0).argmax(1)) for i, g in enumerate(groups)]
        print(f"== {name} x{args.ensemble}: mean within 25 cm / 2 deg {100 * np.mean(shares):.1f}%", flush=True)
    spaces = [("", F.normalize(Eq, dim=1) @ F.normalize(E, dim=1).T)]  # (Q, samples) cosine
    for d in [int(v) for v in args.knn_dims.split(",") if v]:
        if d < E.shape[1]:  # PCA of the training samples (what a gate would have to store: samples x d)
            mu = E.mean(0)
            _, _, V = torch.linalg.svd(E - mu, full_matrices=False)
            P = V[:d].T
            spaces.append((f", pca {d}", F.normalize((Eq - mu) @ P, dim=1) @ F.normalize((E - mu) @ P, dim=1).T))
    spaces.append((", images only", spaces[0][1][:, :len(ffeat)]))  # the mapping images, not their views
    for (tag, sim), k in [(sp, k) for sp in spaces for k in [int(v) for v in args.knn.split(",") if v]]:
        # no network: the targets of the k most similar mapping images / views, each vote weighted by its
        # similarity (k = 1: the nearest one's target)
        s_Qk, i_Qk = sim.topk(k, dim=1)
        votes = torch.zeros(Q, K).scatter_add_(1, T[i_Qk], s_Qk.clamp(min=1e-6))
        score(f"knn-{k} ({name}{tag}, cosine)", votes.argmax(1).numpy())
        # the gates' probabilities times the vote's shares (+1 % of a vote, so no expert is ruled out outright)
        share = (votes / votes.sum(1, keepdim=True)).numpy() + 0.01
        each = [100 * score("", (p * share).argmax(1), quiet=True) for p in probs]
        print(f"{'gate x knn-' + str(k) + ' (' + name + tag + ')':34s} within 25 cm / 2 deg per gate seed "
              f"{[round(v, 1) for v in each]}, mean {np.mean(each):.1f}%", flush=True)
