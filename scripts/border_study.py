"""Are the queries the gate sends astray near a region's border? Reads a `mace bench localization` JSON and the
MACE map it evaluated (no localization runs): per test query, the region of its nearest mapping camera (the
routing ground truth, as the bench counts it), the expert the gate routed it to, and the border overlap
(`mace map --overlap R`) at which the routed expert would have trained on that nearest camera's frame
(R = d(camera, routed centre) / d(camera, own centre) - 1; 0 for its own region), its margin (how much nearer
that camera is to its own region's centre than to the next one) and how far the query is from the routed region's
nearest mapping camera. The centres are the map's own k-means (``partition_cameras`` again, with the map's seed).

    .venv/bin/python scripts/border_study.py BENCH.json MACE.mace DATA [--rows MACE,Poker] [--overlaps 0.25,0.5,1]

Prints the queries the first row does not put within 25 cm / 2 deg where the second does, with their R, and how
many of them each overlap would cover; then the same counts for every misrouted query. Distances in the
capture's unit, camera centres from camera-to-world poses.
"""
import argparse
import json

import numpy as np

from mace_engine.data import load_capture
from mace_engine.model.mapfile import load_map
from mace_engine.train.partition import nearest_camera, partition_cameras


def within(f) -> bool:
    return bool(f["localized"] and f["t_err_cm"] is not None and f["t_err_cm"] <= 25 and f["r_err_deg"] <= 2)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("bench")
    p.add_argument("map")
    p.add_argument("data")
    p.add_argument("--rows", default="MACE,Poker")
    p.add_argument("--overlaps", default="0.25,0.5,1")
    args = p.parse_args()
    a, b = args.rows.split(",")
    overlaps = [float(x) for x in args.overlaps.split(",")]
    frames = json.load(open(args.bench))["frames"]
    m = load_map(args.map)
    cams = m.scene["mapping_cameras"]
    pos_M3 = np.array([np.array(c["c2w"])[:3, 3] for c in cams])
    cluster_M = np.array([c["cluster"] for c in cams])
    K = int(cluster_M.max()) + 1
    labels_M, centres_K3 = partition_cameras(pos_M3, K, m.config["map"]["seed"])
    if not np.array_equal(labels_M, cluster_M):
        raise SystemExit(f"{args.map}: k-means with the map's seed does not give the map's clusters")
    truth = {f.name: f.c2w_44[:3, 3] for f in load_capture(args.data).split("test")}
    by_a = {f["name"]: f for f in frames[a]}
    by_b = {f["name"]: f for f in frames[b]}
    names = sorted(by_a)
    q_Q3 = np.stack([truth[n] for n in names])
    cam_Q, _ = nearest_camera(pos_M3, q_Q3)
    rows = []
    for n, q_3, c in zip(names, q_Q3, cam_Q):
        fa, fb = by_a[n], by_b[n]
        home, routed = int(cluster_M[c]), int(fa["routed_expert"])
        d_K = np.linalg.norm(centres_K3 - pos_M3[c], axis=1)
        to_routed = np.linalg.norm(pos_M3[cluster_M == routed] - q_3, axis=1).min()
        rows.append({"name": n, "home": home, "routed": routed, "poker": int(fb["expert"]) if fb.get("expert") is not None else -1,
                     "R": float(d_K[routed] / d_K[home] - 1.0), "to_routed": float(to_routed),
                     "margin": float(np.delete(d_K, home).min() - d_K[home]) if K > 1 else np.inf,
                     "a_ok": within(fa), "b_ok": within(fb)})
    astray = [r for r in rows if r["b_ok"] and not r["a_ok"]]
    print(f"{len(rows)} queries; {a} within 25 cm / 2 deg {sum(r['a_ok'] for r in rows)}, {b} {sum(r['b_ok'] for r in rows)}; "
          f"misrouted (not the nearest camera's region) {sum(r['routed'] != r['home'] for r in rows)}")
    print(f"\nwhere {b} is within and {a} is not ({len(astray)}):")
    print("query                 home routed poker      R  margin  to routed")
    for r in astray:
        print(f"{r['name']:22s} {r['home']:4d} {r['routed']:6d} {r['poker']:5d} {r['R']:6.2f} {r['margin']:7.1f} "
              f"{r['to_routed']:10.1f}")
    for label, group in ((f"{b} within, {a} not", astray), ("misrouted", [r for r in rows if r["routed"] != r["home"]])):
        covered = ", ".join(f"R {o:g}: {sum(r['R'] <= o for r in group)}" for o in overlaps)
        print(f"{label}: {len(group)}; the routed expert trains on the nearest camera's frame at {covered}")


if __name__ == "__main__":
    main()
