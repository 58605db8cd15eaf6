"""How the keypoint refinement's settings change a map's accuracy (``localize.refine``).

usage: python scripts/keypoint_refine.py MAP DATA [--frames 8] [--radius-px 24] [--px 2,3,4] [--min-inliers 50]
       [--rematch 0,1] [--rematch-px 8] [--no-rejected] [--save MAP_WITH_LANDMARKS]

Localizes the test split with the map's gate and experts and the engine's refinement at each RANSAC
threshold of ``--px`` (per 240 px of the working short side), after the row of the experts' own poses.
A map from before landmarks gets them here, triangulated from DATA's mapping split by the mapping's own
code (``triangulate_frames`` at the map's recorded settings); ``--save`` writes that map.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.evaluate import evaluate_many
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.refine import RefineConfig
from mace_engine.model.landmarks import Landmarks
from mace_engine.model.mapfile import load_map, save_map
from mace_engine.train.triangulate import TriangulationConfig, triangulate_frames


def add_landmarks(scene_map, capture) -> None:
    frames = capture.split("train")
    loaded = [load_frame_image(f, scene_map.short_side) for f in frames]
    recorded = scene_map.map_config.get("triangulation", {})
    cfg = TriangulationConfig(**{k: v for k, v in recorded.items() if k in TriangulationConfig.__dataclass_fields__})
    c2ws_F44 = np.stack([f.c2w_44 for f in frames])
    scene_map.landmarks = Landmarks.from_frames(
        triangulate_frames([im for im, _ in loaded], [K for _, K in loaded], c2ws_F44, cfg), c2ws_F44)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map", type=Path)
    ap.add_argument("data", type=Path)
    d = RefineConfig()
    ap.add_argument("--frames", type=int, default=d.frames)
    ap.add_argument("--radius-px", type=float, default=d.radius_px)
    ap.add_argument("--px", default=f"{d.reproj_px_per_240:g}")
    ap.add_argument("--min-inliers", type=int, default=d.min_inliers)
    ap.add_argument("--rematch", default=f"{d.rematch_passes}",
                    help="comma-separated rematch passes to compare (each at --rematch-px)")
    ap.add_argument("--rematch-px", type=float, default=d.rematch_px)
    ap.add_argument("--no-rejected", action="store_true", help="refine only the poses the guard accepted")
    ap.add_argument("--save", type=Path, default=None)
    args = ap.parse_args()
    scene_map = load_map(args.map)
    capture = load_capture(args.data)
    if scene_map.landmarks is None:
        add_landmarks(scene_map, capture)
        if args.save:
            save_map(scene_map, args.save)
    enc = encoder_from_info(scene_map.encoder)
    base = dataclasses.replace(d, frames=args.frames, radius_px=args.radius_px, min_inliers=args.min_inliers,
                               from_rejected=not args.no_rejected)
    locs = {"experts' poses": Localizer(scene_map, enc, refine=dataclasses.replace(base, enabled=False))}
    for px in (float(x) for x in args.px.split(",")):
        for n in (int(x) for x in args.rematch.split(",")):
            cfg = dataclasses.replace(base, reproj_px_per_240=px, rematch_passes=n, rematch_px=args.rematch_px)
            locs[f"refined, {px:g} px" + (f", +{n} at {args.rematch_px:g} px" if n else "")] = Localizer(scene_map, enc, refine=cfg)
    for name, res in evaluate_many(locs, capture, "test").items():
        s = res["summary"]
        refined = np.mean([bool(f["refinement"] and f["refinement"]["refined"]) for f in res["frames"]])
        print(f"{name:>30}: localized {s['pct_localized']:5.1f} %, within 25 cm / 2 deg {s['pct_25cm_2deg']:5.1f} %, "
              f"10 cm / 5 deg {s['pct_10cm_5deg']:5.1f} %, median {s['median_t_cm']:6.1f} cm / {s['median_r_deg']:5.2f} deg, "
              f"latency {s['latency_ms_median']:5.1f} ms, refined {100 * refined:5.1f} %", flush=True)


if __name__ == "__main__":
    main()
