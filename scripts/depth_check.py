"""How far a map's scene coordinates are from a synthetic scene's rendered depth, per cell.

usage: python scripts/depth_check.py MAP DATA [--split train|test] [--every N] [--targets] [--region C]

For every N-th frame of the split: the map's routed expert predicts one world point per textured cell (the
cells PnP uses); the rendered depth (``DATA/SPLIT/depth/NAME.npy``, planar camera z, as ``mace synth``
writes it) at the cell's pixel gives the true point. Prints the median 3D error, the reprojection error of
the predicted points under the frame's ground-truth pose (px at working resolution), and the predicted /
true camera-frame depth ratio, overall and by true depth. A ratio far above 1 with a small reprojection
error is the failure the depth prior is for: points on the right rays at the wrong depth.

``--targets`` (train split): also the same numbers apart for the cells that hold one of the frame's
triangulated keypoints (``train.triangulate`` at its defaults, the mapping's depth targets) and the cells that
do not. ``--region C``: only the frames of region C of a ``scripts/region_render.py`` folder (its
``region.json`` labels).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from export.conventions import backproject_depth, project_points
from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders.registry import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.model.mapfile import load_map

DEPTH_BINS_M = ((0, 5), (5, 10), (10, 20), (20, 40), (40, np.inf))


def depth_bins(z_M: np.ndarray):
    """``(label, mask (M,) bool)`` for each of DEPTH_BINS_M (true camera-frame depth, m) that holds a value
    of ``z_M``; the label reads ``"5-10"``, ``"40-inf"``."""
    for lo, hi in DEPTH_BINS_M:
        s = (z_M >= lo) & (z_M < hi)
        if s.any():
            yield f"{lo}-{hi:g}", s


def cell_points(loc: Localizer, frame, data: Path, split: str):
    """(working image ``(H, W, 3)``, K, pixels ``(M, 2)``, true world points ``(M, 3)``, the routed expert's
    world points ``(M, 3)``) over the frame's textured cells with a rendered depth (z > 0)."""
    image, K = load_frame_image(frame, loc.map.short_side)
    feats, pts_N3, _, _ = loc.predict(image)
    keep_N, pix_M2 = loc.cells(image, *feats.shape[1:])
    depth = np.load(data / split / "depth" / (Path(frame.name).stem + ".npy"))
    if depth.shape != image.shape[:2]:
        depth = cv2.resize(depth, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
    u = np.clip(np.round(pix_M2[:, 0]).astype(int), 0, image.shape[1] - 1)
    v = np.clip(np.round(pix_M2[:, 1]).astype(int), 0, image.shape[0] - 1)
    z_M = depth[v, u]
    ok = z_M > 0
    true_M3 = backproject_depth(K, frame.c2w_44, pix_M2[ok], z_M[ok])
    return image, K, pix_M2[ok], true_M3, pts_N3.numpy()[keep_N][ok]


def frame_cells(loc: Localizer, frame, data: Path, split: str, target_px_T2: np.ndarray | None = None):
    """(true depth M, 3D error M, reprojection error px M, depth ratio M) over the frame's textured cells
    with a rendered depth; with ``target_px_T2`` (pixels of the frame's triangulated keypoints) also (M,)
    bool: the cell holds one."""
    _, K, pix_M2, true_M3, pred_M3 = cell_points(loc, frame, data, split)
    _, z_M = project_points(K, frame.c2w_44, true_M3)
    proj_M2, pred_z_M = project_points(K, frame.c2w_44, pred_M3)
    reproj_M = np.abs(proj_M2 - pix_M2).sum(axis=1)
    out = (z_M, np.linalg.norm(pred_M3 - true_M3, axis=1), reproj_M, pred_z_M / z_M)
    if target_px_T2 is None:
        return out
    cell = lambda px: np.round((px - loc.encoder.cell_offset_px) / 8).astype(int) @ np.array([1, 1 << 20])
    return out + (np.isin(cell(pix_M2), cell(target_px_T2)),)


def report(name: str, z, err, reproj, ratio) -> None:
    print(f"{name}: {len(z)} cells; 3D error median {np.median(err):.2f} m; "
          f"reprojection median {np.median(reproj):.1f} px (< 5 px: {100 * np.mean(reproj < 5):.0f} %); "
          f"depth ratio median {np.median(ratio):.2f}")
    for label, s in depth_bins(z):
        print(f"  true depth {label} m: {100 * s.mean():.0f} % of cells, 3D error {np.median(err[s]):.2f} m, "
              f"reprojection {np.median(reproj[s]):.1f} px, depth ratio {np.median(ratio[s]):.2f} "
              f"(|ratio - 1| median {np.median(np.abs(ratio[s] - 1)):.2f})")


def keypoint_pixels(frames, short_side: int) -> list[np.ndarray]:
    """Per frame, the pixels of its triangulated keypoints among all of ``frames`` (the mapping's)."""
    from mace_engine.train.triangulate import TriangulationConfig, triangulate_frames

    loaded = [load_frame_image(f, short_side) for f in frames]
    pts = triangulate_frames([im for im, _ in loaded], [K for _, K in loaded], np.stack([f.c2w_44 for f in frames]),
                             TriangulationConfig())
    return [p.pixels_M2 for p in pts]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map", type=Path)
    ap.add_argument("data", type=Path)
    ap.add_argument("--split", default="train", choices=("train", "test"))
    ap.add_argument("--every", type=int, default=8, help="every N-th frame of the split")
    ap.add_argument("--targets", action="store_true", help="apart for cells with / without a keypoint target")
    ap.add_argument("--region", type=int, help="only region C's frames (a scripts/region_render.py folder)")
    args = ap.parse_args()
    if args.targets and args.split != "train":
        ap.error("--targets needs --split train: only mapping frames are triangulated")
    scene_map = load_map(args.map)
    loc = Localizer(scene_map, encoder_from_info(scene_map.encoder))
    frames = load_capture(args.data).split(args.split)
    targets = keypoint_pixels(frames, scene_map.short_side) if args.targets else [None] * len(frames)
    picks = range(0, len(frames), args.every)
    if args.region is not None:
        labels = json.loads((args.data / "region.json").read_text())["labels"]
        picks = [i for i in range(len(frames)) if labels[frames[i].image_path.stem] == args.region][::args.every]
    parts = [frame_cells(loc, frames[i], args.data, args.split, targets[i]) for i in picks]
    cols = [np.concatenate(p) for p in zip(*parts)]
    report(f"{args.split}, {len(parts)} frames", *cols[:4])
    if args.targets:
        for name, s in (("with a keypoint target", cols[4]), ("without", ~cols[4])):
            report(f"  cells {name}", *(c[s] for c in cols[:4]))


if __name__ == "__main__":
    main()
