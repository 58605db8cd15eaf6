"""Deterministic k-means (k-means++ seeding, Lloyd iterations) for camera positions."""
from __future__ import annotations

import numpy as np


def kmeans(points_N3: np.ndarray, k: int, seed: int = 0, iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Returns (centres_K3, labels_N). ``k`` is capped at the number of distinct points."""
    pts = np.asarray(points_N3, dtype=np.float64)
    k = max(1, min(k, len(np.unique(pts.round(9), axis=0))))
    rng = np.random.default_rng(seed)
    centres = [pts[rng.integers(len(pts))]]
    for _ in range(1, k):
        d2 = np.min(((pts[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        centres.append(pts[rng.choice(len(pts), p=d2 / d2.sum())] if d2.sum() > 0 else pts[rng.integers(len(pts))])
    C = np.array(centres)
    labels = np.zeros(len(pts), dtype=np.int64)
    for _ in range(iterations):
        labels = ((pts[:, None] - C[None]) ** 2).sum(-1).argmin(axis=1)
        newC = np.array([pts[labels == j].mean(axis=0) if np.any(labels == j) else C[j] for j in range(k)])
        if np.allclose(newC, C):
            break
        C = newC
    return C, labels
