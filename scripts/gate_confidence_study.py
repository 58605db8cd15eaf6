"""Does the gate's per-frame confidence say when its routing fails? For a map whose gate has a memory
(``--gate-knn``), three signals per test query, each scored by how well it ranks the queries MACE puts within
25 cm / 2 deg above those it does not (AUROC: 0.5 = no better than chance, 1 = perfect):

- the routed expert's probability as routed (MLP x vote at the map's power);
- the MLP's own probability for that expert, softmax(z + b) (the memory dropped);
- ``gate_vote``: the routed expert's share of the nearest samples' vote;
- ``gate_confidence`` (``GateReadout.confident_BK``): its probability at vote power min(P, 1), MLP x vote.

    .venv/bin/python scripts/gate_confidence_study.py MAP.mace DATA BENCH.json [--row MACE]

``BENCH.json``: a ``mace bench localization`` run on that map (its per-frame errors for ``--row``). Prints one
line per signal (AUROC; success rate where the signal is at its top value / below it).
"""
import argparse
import json

import numpy as np
import torch

from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.model.gate import gate_from_state_dict, without_memory
from mace_engine.model.mapfile import load_map
from mace_engine.train.buffer import to_tensor


def auroc(score_Q: np.ndarray, ok_Q: np.ndarray) -> float:
    """P(score of a success > score of a failure), ties counted half (Mann-Whitney)."""
    pos, neg = score_Q[ok_Q], score_Q[~ok_Q]
    if not len(pos) or not len(neg):
        return float("nan")
    return float(((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg)))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("map")
    p.add_argument("data")
    p.add_argument("bench_json")
    p.add_argument("--row", default="MACE")
    args = p.parse_args()
    m = load_map(args.map)
    loc = Localizer(m, encoder_from_info(m.encoder, None))
    if loc.gate is None or not loc.gate.cfg.memory:
        raise SystemExit(f"{args.map}: the gate has no memory (map it with --gate-knn)")
    mlp = gate_from_state_dict(without_memory(m.gate["state_dict"]))
    frames = {f["name"]: f for f in json.load(open(args.bench_json))["frames"][args.row]}
    routing, mlp_conf, vote, conf, ok = [], [], [], [], []
    with torch.no_grad():
        for f in load_capture(args.data).split("test"):
            row = frames[f.name]
            img, _ = load_frame_image(f, m.short_side)
            feats = loc.encoder(to_tensor(img)[None])[0]
            keep_N, _ = loc.cells(img, *feats.shape[1:])
            emb_1D = loc.gate.embed(feats, torch.from_numpy(keep_N))[None]
            r = loc.gate.readout(emb_1D)
            k = int(r.probs_BK[0].argmax())
            if k != row["routed_expert"]:
                raise SystemExit(f"{f.name}: routed to {k} here, {row['routed_expert']} in {args.bench_json}")
            routing.append(float(r.probs_BK[0, k]))
            mlp_conf.append(float(mlp.probs(emb_1D)[0, k]))
            vote.append(float(r.vote_BK[0, k]))
            conf.append(float(r.confident_BK[0, k]))
            ok.append(row["localized"] and row["t_err_cm"] <= 25 and row["r_err_deg"] <= 2)
    ok = np.array(ok)
    print(f"{args.map}: {len(ok)} queries, {ok.sum()} within 25 cm / 2 deg ({args.row}); knn {loc.gate.cfg.knn}, "
          f"vote power {loc.gate.cfg.vote_power:g}")
    signals = (("routing probability", routing), ("MLP probability", mlp_conf), ("gate_vote", vote),
               ("gate_confidence", conf))
    for name, s in signals:
        s = np.array(s)
        top = s >= s.max() - 1e-6
        print(f"{name:19s} AUROC {auroc(s, ok):.3f}   median {np.median(s):.3f}   at its top value: "
              f"{top.sum():3d} queries, {100 * ok[top].mean():5.1f} % ok; below: {(~top).sum():3d}, "
              f"{100 * ok[~top].mean() if (~top).any() else float('nan'):5.1f} % ok")


if __name__ == "__main__":
    main()
