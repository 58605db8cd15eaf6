"""How accurate can PnP on a synthetic scene's cells be, given scene coordinates of a known quality?

usage: python scripts/pnp_floor.py MAP DATA [--sigma 0,0.5,1,2,3,4] [--split test]

For every frame of the split, the cells PnP uses (the map's textured cells, at the map's working
resolution) get their true world point from the rendered depth (``DATA/SPLIT/depth/NAME.npy``, planar
camera z). Each row then runs the engine's PnP (``PnPConfig()``: RANSAC, refinement, guard) on those
points with Gaussian noise of ``sigma`` px per axis added to the observed pixels: the error a perfect
expert would have if it were off by ``sigma`` px in every view. The last row is the map itself (the
gate's expert's predictions), with the median reprojection error of its points under the true pose, so
the two can be read against each other: which per-cell accuracy the experts would need for a target
share of frames within 25 cm / 2 deg at this resolution.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from depth_check import cell_points  # scripts/ is on sys.path when this script runs
from export.conventions import project_points
from mace_engine.data import load_capture
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.metrics import pose_errors
from mace_engine.localize.pnp import solve_pnp
from mace_engine.model.mapfile import load_map


def summary(label: str, errs: list[tuple[float, float]], extra: str = "") -> str:
    t = np.array([e[0] for e in errs])
    r = np.array([e[1] for e in errs])
    return (f"{label:>16}: localized {100 * np.isfinite(t).mean():5.1f} %, within 25 cm / 2 deg "
            f"{100 * np.mean((t <= 0.25) & (r <= 2)):5.1f} %, 10 cm / 5 deg {100 * np.mean((t <= 0.10) & (r <= 5)):5.1f} %, "
            f"median {100 * np.median(t):6.1f} cm / {np.median(r):5.2f} deg{extra}")


def solve(frame, W, H, K, pix_M2, pts_M3) -> tuple[float, float]:
    res = solve_pnp(pix_M2, pts_M3, K, W, H)
    return pose_errors(frame.c2w_44, res.c2w_44) if res.localized else (np.inf, np.inf)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map", type=Path)
    ap.add_argument("data", type=Path)
    ap.add_argument("--split", default="test", choices=("train", "test"))
    ap.add_argument("--sigma", default="0,0.5,1,2,3,4", help="pixel noise levels (px at working resolution)")
    args = ap.parse_args()
    scene_map = load_map(args.map)
    loc = Localizer(scene_map, encoder_from_info(scene_map.encoder))
    frames = load_capture(args.data).split(args.split)
    with torch.no_grad():
        cells = []
        for f in frames:
            image, K, pix, true, pred = cell_points(loc, f, args.data, args.split)
            cells.append((f, image.shape[1], image.shape[0], K, pix, true, pred))
    rng = np.random.default_rng(0)
    for sigma in (float(s) for s in args.sigma.split(",")):
        errs, l1 = [], []
        for f, W, H, K, pix, true, _ in cells:
            noise_M2 = rng.normal(0, sigma, pix.shape)
            errs.append(solve(f, W, H, K, pix + noise_M2, true))
            l1.append(np.abs(noise_M2).sum(axis=1))
        print(summary(f"true + {sigma:g} px", errs, f"; noise median {np.median(np.concatenate(l1)):.1f} px (L1)"), flush=True)
    errs, reproj = [], []
    for f, W, H, K, pix, _, pred in cells:
        errs.append(solve(f, W, H, K, pix, pred))
        proj_M2, _ = project_points(K, f.c2w_44, pred)
        reproj.append(np.abs(proj_M2 - pix).sum(axis=1))
    print(summary("map", errs, f"; its points' reprojection error median {np.median(np.concatenate(reproj)):.1f} px (L1)"))


if __name__ == "__main__":
    main()
