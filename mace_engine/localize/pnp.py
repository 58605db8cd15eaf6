"""Absolute pose from 2D-3D matches with poselib's LO-RANSAC PnP (+ non-linear refinement)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib

from export.conventions import invert_rigid, project_points, rigid_from_Rt


@dataclass(frozen=True)
class PnPConfig:
    reproj_px: float = 10.0       # inlier threshold at working resolution
    max_iterations: int = 10000
    min_iterations: int = 100
    # Weak evidence is "not localized", never a made-up pose: fewer than ``min_inliers`` inliers or under
    # ``min_inlier_ratio`` of the cells (genuine frames measured 40-75 %; a blank image 20 %).
    min_inliers: int = 50
    min_inlier_ratio: float = 0.3
    #: After RANSAC (and the guard, on its inliers at ``reproj_px``), refine the pose on the matches within
    #: ``refine_px`` of it (truncated loss), when at least ``min_inliers`` are. None: ACE's 10 px scaled to
    #: the working image's short side (``ACE_REPROJ_PX`` per ``ACE_SHORT_SIDE``), so 5 px on the default
    #: town's 240 px frames and no change at 480 px; 0: off. ``tight_refine_px``.
    refine_px: float | None = None


ACE_REPROJ_PX = 10.0
ACE_SHORT_SIDE = 480


def tight_refine_px(cfg: PnPConfig, width: int, height: int) -> float:
    """The refinement's threshold for a ``width`` x ``height`` working image (0: no refinement).

    RANSAC's 10 px suits ACE's 480 px frames; at 240 px it takes in matches twice as far off in angle. On the
    default town's K = 4 map (12000 iterations) refining on the matches within 5 px put 35.0 % of the
    queries within 25 cm / 2 deg instead of 28.3 %, localized share unchanged (95.0 %); RANSAC itself at 5 px
    gave 40.0 % but localized fewer (90.0 %) and on the tiny scene's coarse map (120 px) at 2.5 px none
    (docs/results/pnp_sweep_default_k4_12000.txt)."""
    px = cfg.refine_px if cfg.refine_px is not None else ACE_REPROJ_PX * min(width, height) / ACE_SHORT_SIDE
    return float(px) if px < cfg.reproj_px else 0.0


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


def pinhole_camera(K_33: np.ndarray, width: int, height: int) -> dict:
    """poselib's camera dict for K (fx, fy, cx, cy; skew ignored) and the image size in pixels."""
    return {"model": "PINHOLE", "width": int(width), "height": int(height),
            "params": [float(K_33[0, 0]), float(K_33[1, 1]), float(K_33[0, 2]), float(K_33[1, 2])]}


def solve_pnp(pixels_N2: np.ndarray, points_N3: np.ndarray, K_33: np.ndarray, width: int, height: int,
              cfg: PnPConfig = PnPConfig()) -> PnPResult:
    """``pixels_N2`` in OpenCV's convention (poselib's pinhole is convention-free: u = fx X/Z + cx)."""
    n = len(pixels_N2)
    ok = np.isfinite(points_N3).all(axis=1)
    if ok.sum() < max(4, cfg.min_inliers):
        return PnPResult(False, None, 0, 0.0, f"only {int(ok.sum())} finite matches")
    camera = pinhole_camera(K_33, width, height)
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
    refine_px = tight_refine_px(cfg, width, height)
    if refine_px > 0 and inliers >= cfg.min_inliers:
        c2w = refine_tight(pixels_N2[ok], points_N3[ok], c2w, K_33, camera, refine_px, cfg.min_inliers)
    if inliers < cfg.min_inliers or ratio < cfg.min_inlier_ratio:
        return PnPResult(False, None, inliers, ratio, f"{inliers} inliers ({100 * ratio:.0f}% of {n} cells; needs "
                                                      f">= {cfg.min_inliers} and >= {100 * cfg.min_inlier_ratio:.0f}%)",
                         estimate_c2w_44=c2w)
    return PnPResult(True, c2w, inliers, ratio, estimate_c2w_44=c2w)


def refine_tight(pixels_M2: np.ndarray, points_M3: np.ndarray, c2w_44: np.ndarray, K_33: np.ndarray, camera: dict,
                 px: float, min_matches: int) -> np.ndarray:
    """``c2w_44`` (camera-to-world) refined on the matches within ``px`` of it (truncated loss at ``px``);
    unchanged when fewer than ``min_matches`` are, or when the refinement returns a non-finite pose."""
    with np.errstate(divide="ignore", invalid="ignore"):  # points behind the camera: never near
        proj_M2, z_M = project_points(K_33, c2w_44, points_M3)
        near_M = (z_M > 1e-9) & (np.linalg.norm(proj_M2 - pixels_M2, axis=1) <= px)
    if near_M.sum() < min_matches:
        return c2w_44
    w2c_44 = invert_rigid(c2w_44)
    pose = poselib.CameraPose()
    pose.R, pose.t = w2c_44[:3, :3], w2c_44[:3, 3]
    pose, _ = poselib.refine_absolute_pose(pixels_M2[near_M].astype(np.float64), points_M3[near_M].astype(np.float64),
                                           pose, camera, {"loss_type": "TRUNCATED", "loss_scale": float(px)})
    out = rigid_from_Rt(np.asarray(pose.R), np.asarray(pose.t))
    return invert_rigid(out) if np.isfinite(out).all() else c2w_44
