"""What sub-pixel keypoints do to the refined poses of existing maps: each map localizes the test split as it
was mapped, with the query keypoints' sub-pixel fit, and with the fit on both sides (the landmarks
triangulated again from the mapping photos with it; the heads, gate and everything else the map's own).

    .venv/bin/python scripts/subpixel_pose.py DATA MAP.mace [MAP.mace ...] [--method softargmax]

Prints per map and variant the share localized, within 25 cm / 2 deg and the median error (every map and
variant interleaved, ``evaluate_many``). The triangulation is re-run with the map's own settings; with
"none" it gives the map's landmarks back (checked: the same count).
"""
import argparse
import dataclasses
import logging

import numpy as np

from mace_engine.data import load_capture
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.evaluate import evaluate_many
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.refine import RefineConfig
from mace_engine.model.landmarks import Landmarks
from mace_engine.model.mapfile import load_map
from mace_engine.train.buffer import load_images
from mace_engine.train.triangulate import TriangulationConfig, triangulate_frames


def landmarks_with(m, frames, method: str, cache: dict) -> Landmarks:
    """The map's triangulation re-run with ``method``; maps of one capture with the same settings and working
    resolution (an ACE and a MACE map) share one run in ``cache``."""
    fields = {f.name for f in dataclasses.fields(TriangulationConfig)}
    cfg = TriangulationConfig(**{k: v for k, v in m.map_config.get("triangulation", {}).items() if k in fields})
    cfg = dataclasses.replace(cfg, subpixel=method)
    key = (m.short_side, cfg)
    if key not in cache:
        images = load_images(frames, m.short_side)
        c2ws_F44 = np.stack([f.c2w_44 for f in frames])
        points = triangulate_frames([im for im, _, _ in images], [K for _, K, _ in images], c2ws_F44, cfg)
        cache[key] = Landmarks.from_frames(points, c2ws_F44)
    return cache[key]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("data")
    p.add_argument("maps", nargs="+")
    p.add_argument("--method", default="softargmax")
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    capture = load_capture(a.data)
    frames = capture.split("train")
    locs, enc, sub, triangulated = {}, None, RefineConfig(subpixel=a.method), {}
    for path in a.maps:
        m = load_map(path)
        enc = enc or encoder_from_info(m.encoder)
        lm = landmarks_with(m, frames, a.method, triangulated)
        print(f"{path}: {len(m.landmarks)} landmarks as mapped, {len(lm)} with {a.method} keypoints", flush=True)
        locs[f"{path}, as mapped"] = Localizer(m, enc)
        locs[f"{path}, {a.method} query keypoints"] = Localizer(m, enc, refine=sub)
        locs[f"{path}, {a.method} query keypoints and landmarks"] = Localizer(dataclasses.replace(m, landmarks=lm),
                                                                               enc, refine=sub)
    for name, res in evaluate_many(locs, capture, "test").items():
        s = res["summary"]
        print(f"{name}: localized {s['pct_localized']:.1f} %, within 25 cm / 2 deg {s['pct_25cm_2deg']:.1f} %, "
              f"within 10 cm / 5 deg {s['pct_10cm_5deg']:.1f} %, median {s['median_t_cm']:.3f} cm / "
              f"{s['median_r_deg']:.3f} deg", flush=True)


if __name__ == "__main__":
    main()
