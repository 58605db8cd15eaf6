"""A structure-based baseline: SIFT, matching, triangulation with the known training poses, PnP.

For every pair of training images: SIFT (OpenCV) + ratio-test matching, triangulation with the
ground-truth poses, points kept when they reproject within ``tri_px`` in both views and lie in front.
Each query's SIFT descriptors are matched to the triangulated points' descriptors (ratio test), then
``poselib`` LO-RANSAC PnP, as for the learned localizers. It needs no training; it stores descriptors.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from export.conventions import invert_rigid
from mace_engine.data import Capture
from mace_engine.data.images import load_frame_image
from mace_engine.localize.metrics import pose_errors, summarize
from mace_engine.localize.pnp import PnPConfig, solve_pnp
from mace_engine.progress import Progress


@dataclass(frozen=True)
class StructureConfig:
    short_side: int = 480
    ratio: float = 0.8
    tri_px: float = 2.0
    max_features: int = 8000
    pnp: PnPConfig = PnPConfig(reproj_px=4.0, min_inliers=20, min_inlier_ratio=0.0)


def _sift(image_HW3: np.ndarray, n: int):
    gray = cv2.cvtColor(image_HW3, cv2.COLOR_RGB2GRAY)
    kps, desc = cv2.SIFT_create(nfeatures=n).detectAndCompute(gray, None)
    pts = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)  # OpenCV keypoints: pixel centres at integers
    return pts, (desc if desc is not None else np.zeros((0, 128), np.float32))


def _ratio_matches(d1: np.ndarray, d2: np.ndarray, ratio: float) -> np.ndarray:
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), int)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    return np.array([[m.queryIdx, m.trainIdx] for m, n in (p for p in knn if len(p) == 2) if m.distance < ratio * n.distance],
                    int).reshape(-1, 2)


def build_structure(capture: Capture, cfg: StructureConfig) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated points (M, 3) and one SIFT descriptor each (M, 128)."""
    frames = capture.split("train")
    views = []
    for f in frames:
        image, K = load_frame_image(f, cfg.short_side)
        pts, desc = _sift(image, cfg.max_features)
        views.append((K, invert_rigid(f.c2w_44), pts, desc))
    X_all, D_all = [], []
    pairs = [(i, j) for i in range(len(views)) for j in range(i + 1, len(views))]
    with Progress("triangulate", len(pairs)) as bar:
        for n, (i, j) in enumerate(pairs):
            (Ki, Ti, pi, di), (Kj, Tj, pj, dj) = views[i], views[j]
            m = _ratio_matches(di, dj, cfg.ratio)
            bar.update_to(n + 1)
            if len(m) < 8:
                continue
            Pi, Pj = Ki @ Ti[:3], Kj @ Tj[:3]
            Xh = cv2.triangulatePoints(Pi, Pj, pi[m[:, 0]].T, pj[m[:, 1]].T)
            X = (Xh[:3] / Xh[3]).T
            ok = np.ones(len(X), bool)
            for P, T, p in ((Pi, Ti, pi[m[:, 0]]), (Pj, Tj, pj[m[:, 1]])):
                z = X @ T[:3, :3].T[:, 2] + T[2, 3]
                uvw = np.c_[X, np.ones(len(X))] @ P.T
                err = np.linalg.norm(uvw[:, :2] / uvw[:, 2:3] - p, axis=1)
                ok &= (z > 0) & (err < cfg.tri_px)
            X_all.append(X[ok])
            D_all.append(di[m[ok, 0]])
    if not X_all:
        return np.zeros((0, 3)), np.zeros((0, 128), np.float32)
    return np.concatenate(X_all), np.concatenate(D_all)


def evaluate_structure(capture: Capture, cfg: StructureConfig = StructureConfig(), split: str = "test") -> dict:
    t0 = time.perf_counter()
    X, D = build_structure(capture, cfg)
    build_s = time.perf_counter() - t0
    rows = []
    for f in capture.split(split):
        t = time.perf_counter()
        image, K = load_frame_image(f, cfg.short_side)
        pts, desc = _sift(image, cfg.max_features)
        m = _ratio_matches(desc, D, cfg.ratio)
        res = solve_pnp(pts[m[:, 0]], X[m[:, 1]], K, image.shape[1], image.shape[0], cfg.pnp)
        row = {"name": f.name, "localized": res.localized, "inliers": res.inliers, "t_err_cm": None, "r_err_deg": None,
               "timings_ms": {"total": 1e3 * (time.perf_counter() - t)}}
        if res.localized:
            te, re = pose_errors(f.c2w_44, res.c2w_44)
            row["t_err_cm"], row["r_err_deg"] = 100 * te, re
        rows.append(row)
    return {"summary": summarize(rows), "frames": rows, "build_s": build_s, "points": len(X)}
