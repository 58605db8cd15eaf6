"""Pose errors and summaries.

Rotation error: both rotations projected onto SO(3), then the angle of R_gt^T R_est by an atan2 form
(acos of (trace - 1) / 2 loses precision near zero: ground truth orthonormal to ~1e-6 puts a ~0.1
degree floor under it). Translation error: distance between camera centres, in the capture's unit.
"""
from __future__ import annotations

import math

import numpy as np

from export.conventions import project_to_so3

DEFAULT_THRESHOLDS = ((0.05, 5.0), (0.10, 5.0), (0.25, 2.0))  # (metres, degrees)


def rotation_error_deg(R_gt_33: np.ndarray, R_est_33: np.ndarray) -> float:
    R = project_to_so3(R_gt_33).T @ project_to_so3(R_est_33)
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    c = (np.trace(R) - 1) / 2
    return math.degrees(math.atan2(s, c))


def pose_errors(c2w_gt_44: np.ndarray, c2w_est_44: np.ndarray) -> tuple[float, float]:
    """(translation error in the capture's unit, rotation error in degrees)."""
    return (float(np.linalg.norm(c2w_gt_44[:3, 3] - c2w_est_44[:3, 3])),
            rotation_error_deg(c2w_gt_44[:3, :3], c2w_est_44[:3, :3]))


def threshold_key(t_m: float, r_deg: float) -> str:
    return f"pct_{round(t_m * 100)}cm_{r_deg:g}deg"


def _or_inf(x) -> float:
    return math.inf if x is None else float(x)


def summarize(frames: list[dict], thresholds=DEFAULT_THRESHOLDS) -> dict:
    """``frames``: dicts with localized, t_err_cm, r_err_deg, timings_ms. Unlocalized frames count as
    failures in every threshold; medians are over all frames (inf for failures)."""
    n = len(frames)
    t = np.array([f["t_err_cm"] if f["localized"] else np.inf for f in frames], dtype=np.float64)
    r = np.array([f["r_err_deg"] if f["localized"] else np.inf for f in frames], dtype=np.float64)
    out = {"n_frames": n, "pct_localized": 100.0 * np.mean([f["localized"] for f in frames]) if n else 0.0,
           "median_t_cm": float(np.median(t)) if n else math.inf, "median_r_deg": float(np.median(r)) if n else math.inf}
    for tm, rd in thresholds:
        out[threshold_key(tm, rd)] = 100.0 * float(np.mean((t <= tm * 100) & (r <= rd))) if n else 0.0
    # The same medians over RANSAC's poses before the not-localized guard (inf where PnP found none):
    # they compare methods that all fail the guard.
    tu = np.array([_or_inf(f.get("t_err_unguarded_cm")) for f in frames], dtype=np.float64)
    ru = np.array([_or_inf(f.get("r_err_unguarded_deg")) for f in frames], dtype=np.float64)
    out["median_t_cm_unguarded"] = float(np.median(tu)) if n else math.inf
    out["median_r_deg_unguarded"] = float(np.median(ru)) if n else math.inf
    for stage in ("total", "encoder", "head", "ransac"):
        vals = [f["timings_ms"][stage] for f in frames if stage in f.get("timings_ms", {})]
        key = "latency_ms" if stage == "total" else f"latency_ms_{stage}"
        out[f"{key}_median"] = float(np.median(vals)) if vals else math.nan
        out[f"{key}_p90"] = float(np.percentile(vals, 90)) if vals else math.nan
    return out
