"""``mace bench keypoints``: how precisely XFeat's keypoints sit, with and without the sub-pixel peak fit.

Photos seen through a known homography: each photo (full resolution) is reduced by area to a short side of
``short_side`` px (view A) and, warped at full resolution by a random homography (rotation, scale,
perspective, a fractional shift), reduced the same way (view B): two views of a plane with the same
anti-aliasing. Every keypoint of A is sent to B by the known map; its error is the distance to the nearest
keypoint of B within ``max_px``. Both views are detected the same way, so the error is that of two
detections, as a match's is in PnP.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from mace_engine.data.readers.ace import IMAGE_SUFFIXES  # the photos a dataset folder may hold
from mace_engine.encoders.keypoints import SUBPIXEL_METHODS, KeypointDetector
from mace_engine.errors import DatasetError, MaceError

COLUMNS = ["subpixel", "keypoints", "median_px", "mean_px", "rms_px", "pct_within_0_5px"]


def reduce_image(image_HW3: np.ndarray, s: float) -> np.ndarray:
    """Reduce by area to 1/s of the size: reduced pixel x <-> full pixel (x + 0.5) s - 0.5 (pixel centres)."""
    h, w = image_HW3.shape[:2]
    return cv2.resize(image_HW3, (round(w / s), round(h / s)), interpolation=cv2.INTER_AREA)


def random_homography(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """3x3, full-resolution pixels, about the image centre: rotation +-8 deg, scale 0.85-1.15, perspective up
    to 1e-4 / px (at a 2048 px long side), shift +-3 px."""
    a, s = np.radians(rng.uniform(-8, 8)), rng.uniform(0.85, 1.15)
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
    R = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
    P = np.eye(3)
    P[2, :2] = rng.uniform(-1e-4, 1e-4, 2) * 2048 / max(w, h)
    T = np.eye(3)
    T[:2, 2] = rng.uniform(-3, 3, 2)
    return np.linalg.inv(c) @ T @ P @ R @ c


def homography_errors(det: KeypointDetector, image_HW3: np.ndarray, H_33: np.ndarray, s: float,
                      max_px: float = 1.5) -> np.ndarray:
    """Distances (reduced pixels) from each keypoint of the reduced RGB photo, sent through ``H_33`` (full
    resolution pixels), to the nearest keypoint of the reduced warped photo; only those within ``max_px`` and
    landing more than 4 px inside view B."""
    h, w = image_HW3.shape[:2]
    a_hw3 = reduce_image(image_HW3, s)
    b_hw3 = reduce_image(cv2.warpPerspective(image_HW3, H_33, (w, h), flags=cv2.INTER_CUBIC), s)
    kpts_a_N2, kpts_b_M2 = det(a_hw3)[0], det(b_hw3)[0]
    if not len(kpts_a_N2) or not len(kpts_b_M2):
        return np.zeros(0)
    p_N3 = np.c_[(kpts_a_N2 + 0.5) * s - 0.5, np.ones(len(kpts_a_N2))] @ H_33.T
    ok = p_N3[:, 2] > 0
    pred_N2 = (p_N3[:, :2] / p_N3[:, 2:] + 0.5) / s - 0.5
    size = np.array(b_hw3.shape[1::-1])
    ok &= ((pred_N2 > 4) & (pred_N2 < size - 5)).all(1)
    d = np.sqrt(((pred_N2[ok, None] - kpts_b_M2[None]) ** 2).sum(-1)).min(1)
    return d[d <= max_px]


def image_paths(dirs: list[Path], stride: int) -> list[Path]:
    """Every ``stride``-th photo of each folder, sorted by name."""
    paths = []
    for d in dirs:
        if not d.is_dir():
            raise DatasetError(d, "not a folder of photos")
        found = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not found:
            raise DatasetError(d, f"no photos in it ({' / '.join(sorted(IMAGE_SUFFIXES))})")
        paths += found[::stride]
    return paths


def run_keypoint_bench(dirs: list[Path], short_side: int = 240, pairs_per_image: int = 3, stride: int = 2,
                       max_px: float = 1.5, seed: int = 0) -> dict:
    """Every sub-pixel method on the same view pairs; one row per method."""
    dets = {m: KeypointDetector(subpixel=m) for m in SUBPIXEL_METHODS}
    errs = {m: [] for m in dets}
    rng = np.random.default_rng(seed)
    paths = image_paths(dirs, stride)
    for path in paths:
        bgr = cv2.imread(str(path))
        if bgr is None:
            raise DatasetError(path, "not a readable image")
        image = np.ascontiguousarray(bgr[..., ::-1])
        s = min(image.shape[:2]) / short_side
        for _ in range(pairs_per_image):
            H_33 = random_homography(rng, image.shape[1], image.shape[0])
            for m, det in dets.items():
                errs[m].append(homography_errors(det, image, H_33, s, max_px))
    rows = []
    for m, e in errs.items():
        e = np.concatenate(e)
        if not len(e):
            raise MaceError(f"no keypoint of {len(paths)} photos found its partner within {max_px} px with "
                            f"subpixel={m}: photos without texture, or a short side too small for XFeat?")
        rows.append({"subpixel": m, "keypoints": int(len(e)), "median_px": float(np.median(e)),
                     "mean_px": float(e.mean()), "rms_px": float(np.sqrt((e ** 2).mean())),
                     "pct_within_0_5px": float(100 * (e <= 0.5).mean())})
    return {"benchmark": "keypoints", "folders": [str(d) for d in dirs], "photos": len(paths),
            "view_pairs": len(paths) * pairs_per_image, "short_side": short_side, "max_px": max_px, "seed": seed,
            "threads": torch.get_num_threads(), "rows": rows,
            "notes": [f"error: distance from a keypoint of view A, sent to view B by the known homography, to the "
                      f"nearest keypoint of B within {max_px} px (reduced pixels, both views detected alike)",
                      "none = XFeat's integer heatmap peaks; parabola = per-axis vertex; softargmax = 3x3 "
                      "heatmap-weighted mean (the mapping default)"]}
