"""What limits the keypoint refinement's precision: the same maps localize the test split with their own
landmarks and with each landmark moved along its own pixel ray (in the mapping frame that holds it) to the
rendered depth there, i.e. exact depths and the keypoints' own pixels. Synthetic scenes only (they have
depth); landmarks over a depth edge (neighbouring depths more than 3 % apart) are dropped from the exact set.

    .venv/bin/python scripts/landmark_truth.py DATA MAP.mace [MAP.mace ...]

Prints the landmarks' depth error (median, 90th percentile) and, per map and landmark set, the share
localized, within 25 cm / 2 deg and the median error (every map and set interleaved, ``evaluate_many``).
Depths are planar (camera z), the capture's K at the depth maps' resolution, which must be the map's
working resolution (the towns: 320x240 at short side 240).
"""
import dataclasses
import sys

import numpy as np

from export.conventions import backproject_depth, project_points
from mace_engine.data import load_capture
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.evaluate import evaluate_many
from mace_engine.localize.localizer import Localizer
from mace_engine.model.landmarks import Landmarks
from mace_engine.model.mapfile import load_map


def exact_landmarks(lm, frames, edge_ratio: float = 1.03):
    """A copy of ``lm`` with each point at the rendered depth along its pixel ray; the relative depth errors."""
    P_L3 = lm.points_L3.astype(np.float64)
    keep_L, rel_L = np.zeros(len(P_L3), bool), np.full(len(P_L3), np.nan)
    for fi, f in enumerate(frames):
        idx = np.nonzero(lm.frame_L == fi)[0]
        if not len(idx):
            continue
        depth_HW = np.load(f.depth_path).astype(np.float64)
        H, W = depth_HW.shape
        uv_N2, z_N = project_points(f.K_33, f.c2w_44, P_L3[idx])
        u, v = uv_N2[:, 0], uv_N2[:, 1]
        x0, y0 = np.clip(np.floor(u).astype(int), 0, W - 2), np.clip(np.floor(v).astype(int), 0, H - 2)
        d4_N4 = np.stack([depth_HW[y0, x0], depth_HW[y0, x0 + 1], depth_HW[y0 + 1, x0], depth_HW[y0 + 1, x0 + 1]], 1)
        ok = (u >= 0) & (v >= 0) & (u < W - 1) & (v < H - 1) & (d4_N4.min(1) > 0)
        ok &= d4_N4.max(1) <= edge_ratio * d4_N4.min(1)  # bilinear depth is meaningless across an edge
        a, b = u - x0, v - y0
        d_N = (d4_N4[:, 0] * (1 - a) * (1 - b) + d4_N4[:, 1] * a * (1 - b) + d4_N4[:, 2] * (1 - a) * b
               + d4_N4[:, 3] * a * b)
        world_N3 = backproject_depth(f.K_33, f.c2w_44, uv_N2, d_N)
        rel_L[idx[ok]] = np.abs(z_N[ok] - d_N[ok]) / d_N[ok]
        P_L3[idx[ok]], keep_L[idx[ok]] = world_N3[ok], True
    sel = np.nonzero(keep_L)[0]
    return Landmarks(P_L3[sel].astype(np.float32), lm.descriptors_LC[sel], lm.frame_L[sel], lm.centres_F3,
                     lm.axes_F3), rel_L[sel]


def main(data: str, map_paths: list[str]) -> None:
    capture = load_capture(data)
    frames = capture.split("train")
    locs, enc = {}, None
    for path in map_paths:
        m = load_map(path)
        enc = enc or encoder_from_info(m.encoder)
        exact_lm, rel = exact_landmarks(m.landmarks, frames)
        print(f"{path}: {len(rel)} of {len(m.landmarks)} landmarks off depth edges; their depth error median "
              f"{100 * np.median(rel):.2f} %, 90th percentile {100 * np.percentile(rel, 90):.2f} %", flush=True)
        locs[f"{path}, its landmarks"] = Localizer(m, enc)
        locs[f"{path}, exact depths"] = Localizer(dataclasses.replace(m, landmarks=exact_lm), enc)
    for name, res in evaluate_many(locs, capture, "test").items():
        s = res["summary"]
        print(f"{name}: localized {s['pct_localized']:.1f} %, within 25 cm / 2 deg {s['pct_25cm_2deg']:.1f} %, "
              f"median {s['median_t_cm']:.3f} cm / {s['median_r_deg']:.3f} deg", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
