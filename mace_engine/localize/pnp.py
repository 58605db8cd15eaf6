"""Absolute pose from 2D-3D matches with poselib's LO-RANSAC PnP (+ non-linear refinement)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib

from export.conventions import invert_rigid, rigid_from_Rt


@dataclass(frozen=True)
class PnPConfig:
    reproj_px: float = 10.0       # inlier threshold at working resolution
    max_iterations: int = 10000
    min_iterations: int = 100
    # Weak evidence is "not localized", never a made-up pose: fewer than ``min_inliers`` inliers or under
    # ``min_inlier_ratio`` of the cells (genuine frames measured 40-75 %; a blank image 20 %).
    min_inliers: int = 50
    min_inlier_ratio: float = 0.3


@dataclass(frozen=True)
class PnPResult:
    localized: bool
    c2w_44: np.ndarray | None     # camera-to-world, OpenCV axes; None when not localized
    inliers: int
    inlier_ratio: float
    reason: str = ""
    # RANSAC's pose (camera-to-world) even when the guard rejected it: for evaluation only (how far off a
    # rejected frame was), never reported as a localization.
    estimate_c2w_44: np.ndarray | None = None


def solve_pnp(pixels_N2: np.ndarray, points_N3: np.ndarray, K_33: np.ndarray, width: int, height: int,
              cfg: PnPConfig = PnPConfig()) -> PnPResult:
    """``pixels_N2`` in OpenCV's convention (poselib's pinhole is convention-free: u = fx X/Z + cx)."""
    n = len(pixels_N2)
    ok = np.isfinite(points_N3).all(axis=1)
    if ok.sum() < max(4, cfg.min_inliers):
        return PnPResult(False, None, 0, 0.0, f"only {int(ok.sum())} finite matches")
    camera = {"model": "PINHOLE", "width": int(width), "height": int(height),
              "params": [float(K_33[0, 0]), float(K_33[1, 1]), float(K_33[0, 2]), float(K_33[1, 2])]}
    ransac = {"max_reproj_error": cfg.reproj_px, "max_iterations": cfg.max_iterations,
              "min_iterations": cfg.min_iterations, "success_prob": 0.9999}
    pose, info = poselib.estimate_absolute_pose(pixels_N2[ok].astype(np.float64), points_N3[ok].astype(np.float64),
                                                camera, ransac, {})
    inliers = int(info.get("num_inliers", 0))
    ratio = inliers / max(1, n)
    w2c = rigid_from_Rt(np.asarray(pose.R), np.asarray(pose.t))
    if not np.isfinite(w2c).all():
        return PnPResult(False, None, inliers, ratio, "RANSAC returned a non-finite pose")
    c2w = invert_rigid(w2c)
    if inliers < cfg.min_inliers or ratio < cfg.min_inlier_ratio:
        return PnPResult(False, None, inliers, ratio, f"{inliers} inliers ({100 * ratio:.0f}% of {n} cells; needs "
                                                      f">= {cfg.min_inliers} and >= {100 * cfg.min_inlier_ratio:.0f}%)",
                         estimate_c2w_44=c2w)
    return PnPResult(True, c2w, inliers, ratio, estimate_c2w_44=c2w)
