"""Keypoint refinement: the expert's pose, refined on the map's landmarks (the mapping photos' triangulated
XFeat keypoints, ``model.landmarks``).

Why: an expert's scene coordinates are off by a structure its neighbouring cells share, which RANSAC
cannot average out: on the default town the true points with 4 px of random noise put 98 % of the queries
within 25 cm / 2 deg and the experts' points (6 px off) 51 % (docs/results/LOG.md, "What the remaining error is"). The
triangulated keypoints are accurate (2.2 % median depth error) and sub-pixel in their views. With the
expert's pose as the prior, the query's own XFeat keypoints are matched to the landmarks of the mapping
frames nearest that pose, only among those that project within ``radius_px`` of the keypoint (guided
matching: no global search, no ambiguity across the town), and PnP on those matches gives the pose.

The expert still does the localizing (which part of the scene, roughly where); the refinement only runs
from its pose. It also starts from RANSAC's pose where the not-localized guard rejected it
(``from_rejected``): a rejected frame becomes localized only on ``min_inliers`` keypoint inliers at
``reproj_px``, far stronger evidence than the guard's. Conventions: pixels OpenCV at the working
resolution, poses camera-to-world with OpenCV axes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from export.conventions import project_points
from mace_engine.localize.pnp import PnPConfig, PnPResult, solve_pnp
from mace_engine.model.landmarks import Landmarks


@dataclass(frozen=True)
class RefineConfig:
    enabled: bool = True
    frames: int = 8                 # mapping frames whose landmarks are matched (nearest the prior pose)
    max_view_angle_deg: float = 60.0
    radius_px: float = 24.0         # a landmark is a candidate where the prior projects it this near a keypoint
    min_cosine: float = 0.8         # descriptor similarity (the triangulation's)
    #: RANSAC threshold per 240 px of the working short side (3 px on the default town; 2-4 px gave the
    #: same shares there: docs/results/keypoint_refine_default.txt).
    reproj_px_per_240: float = 3.0
    min_inliers: int = 50
    min_inlier_ratio: float = 0.3   # of the guided matches
    from_rejected: bool = True
    #: Passes after the first, each from the previous refined pose with candidates within ``rematch_px``
    #: (the prior is then a few pixels off, so a tighter window leaves fewer wrong candidates). One pass on
    #: the default town's K = 4 map: the same share within 25 cm / 2 deg, 10 cm / 5 deg 85.8 -> 88.3 %,
    #: median 4.1 -> 3.9 cm, +9 ms a query (``scripts/keypoint_refine.py MAP DATA --rematch 0,1``).
    rematch_passes: int = 1
    rematch_px: float = 8.0
    #: The query keypoints' sub-pixel fit (``keypoints.SUBPIXEL_METHODS``); None: as the map's triangulation.
    subpixel: str | None = None


@dataclass(frozen=True)
class Refinement:
    c2w_44: np.ndarray | None  # the refined pose, None when the refinement did not hold
    matches: int
    inliers: int


def guided_matches(kp_N2: np.ndarray, desc_NC: np.ndarray, K_33: np.ndarray, c2w_44: np.ndarray,
                   points_L3: np.ndarray, desc_LC: np.ndarray, radius_px: float,
                   min_cosine: float) -> tuple[np.ndarray, np.ndarray]:
    """``(keypoint indices P, landmark indices P)``: pairs that are each other's most similar (unit
    descriptors' cosine >= ``min_cosine``) among the landmarks in front of the camera ``c2w_44`` that
    project within ``radius_px`` of the keypoint."""
    if len(kp_N2) == 0 or len(points_L3) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        proj_L2, z_L = project_points(K_33, c2w_44, points_L3)
    # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b: a matrix product, 25x faster than the broadcast difference here.
    d2_NL = (kp_N2 ** 2).sum(1)[:, None] + (proj_L2 ** 2).sum(1)[None] - 2.0 * kp_N2 @ proj_L2.T
    near_NL = (d2_NL <= radius_px ** 2) & (z_L[None] > 0)
    sim_NL = np.where(near_NL, desc_NC.astype(np.float32) @ desc_LC.astype(np.float32).T, -1.0)
    best_l_N = sim_NL.argmax(axis=1)
    best_n_L = sim_NL.argmax(axis=0)
    n = np.arange(len(kp_N2))
    keep = np.nonzero((best_n_L[best_l_N] == n) & (sim_NL[n, best_l_N] >= min_cosine))[0]
    return keep, best_l_N[keep]


def refine_pose(kp_N2: np.ndarray, desc_NC: np.ndarray, K_33: np.ndarray, width: int, height: int,
                prior_c2w_44: np.ndarray, landmarks: Landmarks, cfg: RefineConfig = RefineConfig()) -> Refinement:
    """The pose from the query's keypoints (pixels ``kp_N2``, unit descriptors ``desc_NC``) matched to the
    landmarks near ``prior_c2w_44``; then ``rematch_passes`` more from the refined pose while they hold."""
    best = _refine_from(kp_N2, desc_NC, K_33, width, height, prior_c2w_44, landmarks, cfg, cfg.radius_px)
    for _ in range(cfg.rematch_passes if best.c2w_44 is not None else 0):
        r = _refine_from(kp_N2, desc_NC, K_33, width, height, best.c2w_44, landmarks, cfg, cfg.rematch_px)
        if r.c2w_44 is None:
            break
        best = r
    return best


def _refine_from(kp_N2, desc_NC, K_33, width, height, prior_c2w_44, landmarks: Landmarks, cfg: RefineConfig,
                 radius_px: float) -> Refinement:
    idx_L = landmarks.of_frames(landmarks.near_frames(prior_c2w_44, cfg.frames, cfg.max_view_angle_deg))
    points_L3 = landmarks.points_L3[idx_L]
    qi, li = guided_matches(kp_N2, desc_NC, K_33, prior_c2w_44, points_L3, landmarks.descriptors(idx_L),
                            radius_px, cfg.min_cosine)
    px = cfg.reproj_px_per_240 * min(width, height) / 240.0
    res: PnPResult = solve_pnp(kp_N2[qi], points_L3[li], K_33, width, height,
                               PnPConfig(reproj_px=px, min_inliers=cfg.min_inliers,
                                         min_inlier_ratio=cfg.min_inlier_ratio, refine_px=0))
    return Refinement(res.c2w_44 if res.localized else None, len(qi), res.inliers)
