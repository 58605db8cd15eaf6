"""How precisely XFeat's keypoints sit, with and without a sub-pixel peak fit: photos seen through a known
homography, their keypoints compared with where the homography sends them.

Each photo (full resolution) is reduced by area to a short side of ``SHORT`` px (A) and, warped at full
resolution by a random homography (rotation, scale, perspective, a fractional shift), reduced the same way
(B): two views of a plane with the same anti-aliasing. Every keypoint of A is sent to B by the known map;
its error is the distance to the nearest keypoint of B within ``MAX_PX``. Both views are detected the same
way, so the error is that of two detections (a match's error in PnP, too).

    .venv/bin/python scripts/keypoint_subpixel.py [IMAGE_DIR ...]

Default folders: ../shared/data/strecha/*/train/rgb and ../shared/data/fox/images.
"""
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from mace_engine.encoders.keypoints import SUBPIXEL_METHODS, KeypointDetector

SHORT, MAX_PX, PAIRS_PER_IMAGE = 240, 1.5, 3


def reduce(image_HW3: np.ndarray, s: float) -> np.ndarray:
    h, w = image_HW3.shape[:2]
    return cv2.resize(image_HW3, (round(w / s), round(h / s)), interpolation=cv2.INTER_AREA)


def random_homography(rng, w: int, h: int) -> np.ndarray:
    """About the image centre: rotation +-8 deg, scale 0.85-1.15, perspective up to 1e-4 / px, shift +-3 px."""
    a, s = np.radians(rng.uniform(-8, 8)), rng.uniform(0.85, 1.15)
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
    R = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
    P = np.eye(3)
    P[2, :2] = rng.uniform(-1e-4, 1e-4, 2) * 2048 / max(w, h)
    T = np.eye(3)
    T[:2, 2] = rng.uniform(-3, 3, 2)
    return np.linalg.inv(c) @ T @ P @ R @ c


def errors(det: KeypointDetector, image_HW3: np.ndarray, H_33: np.ndarray, s: float) -> np.ndarray:
    h, w = image_HW3.shape[:2]
    A = reduce(image_HW3, s)
    B = reduce(cv2.warpPerspective(image_HW3, H_33, (w, h), flags=cv2.INTER_CUBIC), s)
    kA, _ = det(A[..., ::-1].copy())
    kB, _ = det(B[..., ::-1].copy())
    # Reduced pixel x <-> full-resolution pixel (x + 0.5) s - 0.5 (OpenCV centres, INTER_AREA).
    full = (kA + 0.5) * s - 0.5
    p = np.c_[full, np.ones(len(full))] @ H_33.T
    inside = (p[:, 2] > 0)
    full_B = p[:, :2] / p[:, 2:]
    pred = (full_B + 0.5) / s - 0.5
    inside &= (pred[:, 0] > 4) & (pred[:, 1] > 4) & (pred[:, 0] < B.shape[1] - 5) & (pred[:, 1] < B.shape[0] - 5)
    d = np.sqrt(((pred[inside, None] - kB[None]) ** 2).sum(-1)).min(1)
    return d[d <= MAX_PX]


def main(dirs: list[str]) -> None:
    if not dirs:
        root = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
        dirs = [str(p) for p in sorted(root.glob("strecha/*/train/rgb"))] + [str(root / "fox" / "images")]
    torch.set_num_threads(2)
    dets = {m: KeypointDetector(subpixel=m) for m in SUBPIXEL_METHODS}
    errs = {m: [] for m in dets}
    rng = np.random.default_rng(0)
    for d in dirs:
        for path in sorted(Path(d).glob("*.jpg"))[::2]:
            im = cv2.imread(str(path))
            s = min(im.shape[:2]) / SHORT
            for _ in range(PAIRS_PER_IMAGE):
                H = random_homography(rng, im.shape[1], im.shape[0])
                for m, det in dets.items():
                    errs[m].append(errors(det, im, H, s))
    print(f"{len(errs['none'])} view pairs at short side {SHORT} px; error of a keypoint's nearest detection "
          f"within {MAX_PX} px of where the homography sends it")
    print("| sub-pixel | keypoints | median px | mean px | RMS px | within 0.5 px |")
    print("|---|---|---|---|---|---|")
    for m, e in errs.items():
        e = np.concatenate(e)
        print(f"| {m} | {len(e)} | {np.median(e):.3f} | {e.mean():.3f} | {np.sqrt((e ** 2).mean()):.3f} | "
              f"{100 * (e <= 0.5).mean():.1f} % |")


if __name__ == "__main__":
    main(sys.argv[1:])
