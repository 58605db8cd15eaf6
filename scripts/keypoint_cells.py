"""Are a map's scene coordinates better at the query's own XFeat keypoints, and does PnP on those cells alone
localize better?

usage: python scripts/keypoint_cells.py MAP DATA [--split test] [--every N] [--oracle-px 2,4,8]

The mapping's triangulation term gives a target only to cells that hold a triangulated XFeat keypoint, and
the experts fit those cells (``depth_check.py --targets``: 1.03x their depth) and not the others (1.30x at
5-10 m). A query has no triangulated points, but it has keypoints of its own (``triangulate.detect`` at
the mapping's settings). For every N-th frame of the split, the routed expert's points on the textured
cells (the cells PnP uses) are split by whether the cell holds one of the frame's own keypoints, and the
engine's PnP (``PnPConfig()``) runs on all cells, on the keypoint cells only and on the others. The oracle
rows keep only the cells whose points reproject within X px (L1) under the true pose: the share a perfect
cell filter would reach, i.e. what selecting cells could at best buy.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from depth_check import cell_points, depth_bins  # scripts/ is on sys.path when this script runs
from export.conventions import project_points
from mace_engine.data import load_capture
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.model.mapfile import load_map
from mace_engine.train.triangulate import TriangulationConfig, detect
from pnp_floor import solve, summary


def keypoint_mask(pix_M2: np.ndarray, kp_N2: np.ndarray, offset_px: float) -> np.ndarray:
    """``(M,)`` bool: the cell at ``pix_M2`` (its centre) holds one of the keypoints ``kp_N2`` (pixels)."""
    key = lambda px: np.round((np.asarray(px) - offset_px) / 8).astype(np.int64) @ np.array([1, 1 << 20])
    return np.isin(key(pix_M2), key(kp_N2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map", type=Path)
    ap.add_argument("data", type=Path)
    ap.add_argument("--split", default="test", choices=("train", "test"))
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--oracle-px", default="2,4,8")
    args = ap.parse_args()
    scene_map = load_map(args.map)
    loc = Localizer(scene_map, encoder_from_info(scene_map.encoder))
    frames = load_capture(args.data).split(args.split)[::args.every]
    with torch.no_grad():
        cells = [(f, *cell_points(loc, f, args.data, args.split)) for f in frames]
    kps = detect([c[1] for c in cells], TriangulationConfig())
    rows = {"all cells": [], "keypoint cells": [], "other cells": []}
    oracle = {float(x): [] for x in args.oracle_px.split(",")}
    stats = []
    for (f, image, K, pix, true, pred), (kp_N2, _) in zip(cells, kps):
        H, W = image.shape[:2]
        kp_M = keypoint_mask(pix, kp_N2, loc.encoder.cell_offset_px)
        proj_M2, pred_z_M = project_points(K, f.c2w_44, pred)
        _, z_M = project_points(K, f.c2w_44, true)
        reproj_M = np.abs(proj_M2 - pix).sum(axis=1)
        stats.append((z_M, pred_z_M / z_M, reproj_M, kp_M))
        rows["all cells"].append(solve(f, W, H, K, pix, pred))
        rows["keypoint cells"].append(solve(f, W, H, K, pix[kp_M], pred[kp_M]))
        rows["other cells"].append(solve(f, W, H, K, pix[~kp_M], pred[~kp_M]))
        for px, errs in oracle.items():
            s = reproj_M <= px
            errs.append(solve(f, W, H, K, pix[s], pred[s]))
    z, ratio, reproj, kp = (np.concatenate(c) for c in zip(*stats))
    print(f"{args.split}: {len(cells)} frames, {len(z)} textured cells, {100 * kp.mean():.0f} % hold a keypoint")
    for name, s in (("keypoint cells", kp), ("other cells", ~kp)):
        print(f"  {name}: reprojection median {np.median(reproj[s]):.1f} px (<= 4 px: "
              f"{100 * np.mean(reproj[s] <= 4):.0f} %); depth ratio by true depth: " + ", ".join(
                  f"{label} m {np.median(ratio[s][b]):.2f} (|r-1| {np.median(np.abs(ratio[s][b] - 1)):.2f})"
                  for label, b in depth_bins(z[s])))
    for name, errs in rows.items():
        print(summary(name, errs), flush=True)
    for px, errs in oracle.items():
        print(summary(f"oracle <= {px:g} px", errs))


if __name__ == "__main__":
    main()
