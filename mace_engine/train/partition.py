"""Split the mapping cameras into K regions: k-means of their positions (capture units)."""
from __future__ import annotations

import numpy as np

from mace_engine.model.kmeans import kmeans

#: ``--experts auto``: one expert per this many square metres of the cameras' ground footprint.
AREA_PER_EXPERT_M2 = 2500.0
MAX_AUTO_EXPERTS = 8


def partition_cameras(centers_N3: np.ndarray, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(labels (N,) in 0..k-1, centres (k, 3)); every cluster non-empty."""
    if k == 1:
        return np.zeros(len(centers_N3), dtype=np.int64), centers_N3.mean(axis=0, keepdims=True)
    C, labels = kmeans(centers_N3, k, seed)
    if len(C) < k or np.bincount(labels, minlength=k).min() == 0:
        raise ValueError(f"cannot split {len(centers_N3)} cameras into {k} non-empty clusters")
    return labels, C


def nearest_camera(centers_M3: np.ndarray, points_N3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point (N, 3), the index (N,) of the nearest camera centre of (M, 3) and its distance (N,),
    both in the same frame and unit (the capture's). The routing ground truth: a query belongs to the region
    of its nearest mapping camera. Dense (N, M): fine for the thousands of cameras of a capture."""
    d_NM = np.linalg.norm(points_N3[:, None, :] - centers_M3[None, :, :], axis=2)
    idx_N = d_NM.argmin(axis=1)
    return idx_N, d_NM[np.arange(len(points_N3)), idx_N]


def region_frames(centers_N3: np.ndarray, labels_N: np.ndarray, centres_K3: np.ndarray,
                  overlap: float = 0.0) -> list[np.ndarray]:
    """The frames each expert trains on: its region's, plus (``overlap`` > 0) the other regions' frames
    near its border, those whose distance to its centre is at most ``1 + overlap`` times the distance to
    their own region's centre (a margin on the k-means Voronoi border, free of the capture's unit).
    ``overlap`` 0 gives the regions themselves. Returns sorted frame indices per expert."""
    member_NK = np.zeros((len(labels_N), centres_K3.shape[0]), dtype=bool)
    member_NK[np.arange(len(labels_N)), labels_N] = True  # a frame always trains its own region's expert
    if overlap > 0:  # only then a distance test: k-means may stop before its labels match its last centres
        d_NK = np.linalg.norm(centers_N3[:, None, :] - centres_K3[None, :, :], axis=2)
        own_N = d_NK[np.arange(len(labels_N)), labels_N]
        member_NK |= d_NK <= (1.0 + overlap) * own_N[:, None]
    return [np.nonzero(member_NK[:, k])[0] for k in range(centres_K3.shape[0])]


def auto_experts(centers_N3: np.ndarray) -> int:
    """K from the extent of the two widest axes of the camera positions (a ground footprint)."""
    ext = np.sort(centers_N3.max(axis=0) - centers_N3.min(axis=0))[::-1]
    area = float(ext[0] * max(ext[1], 1e-6))
    return int(np.clip(round(area / AREA_PER_EXPERT_M2), 1, MAX_AUTO_EXPERTS))
