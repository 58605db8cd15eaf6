"""How close the triangulated depth targets (``mace_engine/train/triangulate.py``) are to a synthetic scene's
rendered depth.

usage: python scripts/triangulation_check.py DATA ['{"neighbours": 16, ...}']

Triangulates every mapping frame's keypoints at the working resolution (the engine's default: 480 px or the
photos' own short side when smaller) with the TriangulationConfig fields given, then compares each point's
camera-frame depth with the rendered depth (``DATA/train/depth/NAME.npy``) at its pixel. Prints points and
cells per frame, the median and 90th percentile of the relative depth error, and the median ratio per
true-depth bin. A keypoint on a depth edge samples the rendered depth of either side, which inflates the tail.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from export.conventions import project_points
from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.train.mapping import working_short_side
from mace_engine.train.triangulate import TriangulationConfig, triangulate_frames

from depth_check import depth_bins  # scripts/ is on sys.path when this script runs


def main() -> None:
    data = Path(sys.argv[1])
    cfg = replace(TriangulationConfig(), **(json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}))
    frames = load_capture(data).split("train")
    loaded = [load_frame_image(f, working_short_side(frames, 480)) for f in frames]
    t0 = time.perf_counter()
    pts = triangulate_frames([im for im, _ in loaded], [K for _, K in loaded], np.stack([f.c2w_44 for f in frames]), cfg)
    seconds = time.perf_counter() - t0
    ratio, z_true, n_pts, n_cells = [], [], [], []
    for f, (im, K), p in zip(frames, loaded, pts):
        n_pts.append(len(p.pixels_M2))
        if not len(p.pixels_M2):
            continue
        depth = np.load(data / "train" / "depth" / (Path(f.name).stem + ".npy"))
        u = np.clip(np.round(p.pixels_M2[:, 0]).astype(int), 0, depth.shape[1] - 1)
        v = np.clip(np.round(p.pixels_M2[:, 1]).astype(int), 0, depth.shape[0] - 1)
        z = depth[v, u]
        _, z_pred = project_points(K, f.c2w_44, p.points_M3)
        ok = z > 0
        ratio.append(z_pred[ok] / z[ok])
        z_true.append(z[ok])
        n_cells.append(len(set(zip((u // 8).tolist(), (v // 8).tolist()))))
    r, z = np.concatenate(ratio), np.concatenate(z_true)
    e = np.abs(r - 1)
    print(f"{cfg}\n{len(frames)} frames in {seconds:.0f} s; per frame: {np.median(n_pts):.0f} points on "
          f"{np.median(n_cells):.0f} cells (median); relative depth error median {100 * np.median(e):.1f} %, "
          f"90th percentile {100 * np.percentile(e, 90):.1f} %, over 10 %: {100 * np.mean(e > 0.1):.1f} % of points")
    for label, s in depth_bins(z):
        print(f"  true depth {label} m: {100 * s.mean():.0f} % of points, ratio median {np.median(r[s]):.3f}, "
              f"error median {100 * np.median(e[s]):.1f} %")


if __name__ == "__main__":
    main()
