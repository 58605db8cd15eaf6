"""Multi-view depth from the mapping photos and their poses alone: XFeat keypoints matched between
neighbouring mapping frames and triangulated with the known poses.

Why: the reprojection loss pins a cell's point to its pixel's ray but leaves the depth along the ray to
whatever the other views of that point say, and an expert's views of one façade share their heading: on the
default town the experts' query cells 5-10 m away sat at 1.2x their depth and cells beyond 40 m at 0.5x, a
bias shared by a view's cells that PnP cannot average out (docs/results/LOG.md, "What the remaining error is"). Two
views with a baseline pin a keypoint's depth directly. No depth sensor and no SfM: the poses are the
capture's, the matches mutual nearest neighbours of XFeat's sparse descriptors kept only where they agree
with the poses' epipolar geometry, and a keypoint's point is kept only where at least ``min_pairs``
neighbour pairs agree on its depth.

Conventions: pixels in the OpenCV convention at the working resolution, poses camera-to-world with OpenCV
axes, points in world coordinates (the capture's unit).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from export.conventions import backproject_depth, invert_rigid, project_points
from mace_engine.encoders.base import STRIDE, cell_centers
from mace_engine.encoders.keypoints import DETECTION_THRESHOLD, TOP_K, KeypointDetector
from mace_engine.progress import Progress

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriangulationConfig:
    keypoints: int = TOP_K         # XFeat's top-k per frame
    detection_threshold: float = DETECTION_THRESHOLD  # XFeat's (its default): ~750 keypoints on a 320x240 town frame
    #: The keypoints' sub-pixel fit (``keypoints.SUBPIXEL_METHODS``), here and in the localizer's refinement (the
    #: map records it; maps without the key detect as before, "none"). "softargmax" on the default town's seed-0
    #: maps: median 3.89 -> 3.37 cm (MACE), 4.03 -> 3.74 cm (ACE), 0.145 -> 0.119 deg (docs/results/LOG.md,
    #: "Sub-pixel keypoints").
    subpixel: str = "softargmax"
    neighbours: int = 16           # mapping frames matched against each frame (nearest centres)
    far_neighbours: int = 0        # more, at ranks 1.5-4x ``neighbours``: wider baselines for far points
    max_view_angle_deg: float = 60.0  # between optical axes of a pair
    min_cosine: float = 0.8        # descriptor similarity of a mutual nearest neighbour
    max_epipolar_px: float = 1.5   # Sampson distance to the poses' epipolar geometry
    min_angle_deg: float = 2.0     # triangulation angle; smaller ones leave depth loose
    max_reproj_px: float = 1.5     # of the triangulated point in both views
    min_pairs: int = 3             # neighbour pairs whose depths agree
    agree: float = 0.05            # relative depth spread counted as agreement
    #: > 0: a cell without a keypoint point takes the depth of the nearest one within this many pixels
    #: (``spread_to_cells``). Off by default: one region's proxy only, not a full map (docs/results/LOG.md, "Where the
    #: depth bias lives").
    spread_px: float = 0.0


@dataclass
class FramePoints:
    """Triangulated keypoints of one frame: pixels ``(M, 2)`` (working resolution) and world points
    ``(M, 3)``; the keypoints' unit XFeat descriptors ``(P, 64)`` float16 for the first P <= M rows (the
    keypoints; rows after them are cells ``spread_to_cells`` added, which have none)."""
    pixels_M2: np.ndarray
    points_M3: np.ndarray
    descriptors_PC: np.ndarray | None = None


def detect(images_HW3: list[np.ndarray], cfg: TriangulationConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """XFeat keypoints ``(N, 2)`` (pixels) and unit descriptors ``(N, 64)``, float16 (256 KB a frame at
    float32 would be 2.6 GB for 10k frames), per image; ``cfg.keypoints`` and ``cfg.detection_threshold``
    set how many, ``cfg.subpixel`` their sub-pixel fit."""
    detector = KeypointDetector(cfg.keypoints, cfg.detection_threshold, cfg.subpixel)
    out = []
    with Progress("keypoints", len(images_HW3)) as bar:
        for i, im in enumerate(images_HW3):
            out.append(detector(im))
            bar.update_to(i + 1)
    return out


def neighbour_pairs(c2w_F44: np.ndarray, cfg: TriangulationConfig) -> list[list[int]]:
    """Per frame, the indices of up to ``neighbours`` frames with the nearest camera centres among those
    whose optical axes lie within ``max_view_angle_deg`` (the same frame and exact duplicates excluded),
    then ``far_neighbours`` more at geometrically spaced ranks from 1.5x to 4x ``neighbours``."""
    centres_F3 = c2w_F44[:, :3, 3]
    axes_F3 = c2w_F44[:, :3, 2]
    tiny = 1e-6 * max(float(np.ptp(centres_F3, axis=0).max()), 1e-12)  # duplicates: the same camera twice
    min_cos = np.cos(np.radians(cfg.max_view_angle_deg))
    out = []
    for i in range(len(c2w_F44)):  # one row at a time: no F x F matrices for large captures
        dist_F = np.linalg.norm(centres_F3 - centres_F3[i], axis=1)
        cand = np.nonzero((axes_F3 @ axes_F3[i] >= min_cos) & (dist_F > tiny))[0]
        ranked = cand[np.argsort(dist_F[cand])]
        ranks = list(range(min(cfg.neighbours, len(ranked))))
        if cfg.far_neighbours > 0:
            far = np.round(cfg.neighbours * np.geomspace(1.5, 4.0, cfg.far_neighbours)).astype(int)
            ranks += [int(r) for r in np.unique(far) if cfg.neighbours <= r < len(ranked)]
        out.append(ranked[ranks].tolist())
    return out


def mutual_matches(desc_a_NC: np.ndarray, desc_b_MC: np.ndarray, min_cosine: float) -> np.ndarray:
    """``(P, 2)`` index pairs of mutual nearest neighbours with cosine similarity >= ``min_cosine``."""
    if len(desc_a_NC) == 0 or len(desc_b_MC) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    sim_NM = desc_a_NC.astype(np.float32) @ desc_b_MC.astype(np.float32).T
    ab_N = sim_NM.argmax(axis=1)
    ba_M = sim_NM.argmax(axis=0)
    a_P = np.nonzero((ba_M[ab_N] == np.arange(len(ab_N))) & (sim_NM[np.arange(len(ab_N)), ab_N] >= min_cosine))[0]
    return np.stack([a_P, ab_N[a_P]], axis=1)


def _skew(t_3: np.ndarray) -> np.ndarray:
    return np.array([[0, -t_3[2], t_3[1]], [t_3[2], 0, -t_3[0]], [-t_3[1], t_3[0], 0]])


def fundamental(K_a, w2c_a_44, K_b, w2c_b_44) -> np.ndarray:
    """F with ``x_b^T F x_a = 0`` for pixels (homogeneous) of one world point in views a and b."""
    rel_44 = w2c_b_44 @ invert_rigid(w2c_a_44)
    E_33 = _skew(rel_44[:3, 3]) @ rel_44[:3, :3]
    return np.linalg.inv(K_b).T @ E_33 @ np.linalg.inv(K_a)


def sampson_px(F_33: np.ndarray, xa_P2: np.ndarray, xb_P2: np.ndarray) -> np.ndarray:
    """(P,) Sampson distance (px) of correspondences to the epipolar geometry ``F``."""
    ha = np.concatenate([xa_P2, np.ones((len(xa_P2), 1))], axis=1)
    hb = np.concatenate([xb_P2, np.ones((len(xb_P2), 1))], axis=1)
    Fa = ha @ F_33.T
    Ftb = hb @ F_33
    num = np.einsum("pi,pi->p", hb, Fa) ** 2
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def triangulate_pair(K_a, c2w_a_44, xa_P2, K_b, c2w_b_44, xb_P2):
    """Linear (DLT) triangulation of matched pixels ``xa``, ``xb``. Returns world points ``(P, 3)``, the
    triangulation angle (deg, P), the larger reprojection error of the two views (px, P; inf where the point
    is behind either camera) and the depths in views a and b (P each)."""
    w2c_a, w2c_b = invert_rigid(c2w_a_44), invert_rigid(c2w_b_44)
    Pa, Pb = K_a @ w2c_a[:3], K_b @ w2c_b[:3]
    A_P43 = np.stack([xa_P2[:, :1] * Pa[2] - Pa[0], xa_P2[:, 1:] * Pa[2] - Pa[1],
                      xb_P2[:, :1] * Pb[2] - Pb[0], xb_P2[:, 1:] * Pb[2] - Pb[1]], axis=1)
    _, _, vt = np.linalg.svd(A_P43)
    h_P4 = vt[:, -1]
    X_P3 = h_P4[:, :3] / np.where(np.abs(h_P4[:, 3:]) < 1e-12, 1e-12, h_P4[:, 3:])
    errs, depths = [], []
    for K, c2w, x_P2 in ((K_a, c2w_a_44, xa_P2), (K_b, c2w_b_44, xb_P2)):
        with np.errstate(divide="ignore", invalid="ignore"):  # z = 0: rejected below
            px_P2, z_P = project_points(K, c2w, X_P3)
        errs.append(np.where(z_P > 0, np.linalg.norm(px_P2 - x_P2, axis=1), np.inf))  # behind a camera: rejected
        depths.append(z_P)
    ra = X_P3 - c2w_a_44[:3, 3]
    rb = X_P3 - c2w_b_44[:3, 3]
    cos = np.einsum("pi,pi->p", ra, rb) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
    return X_P3, np.degrees(np.arccos(np.clip(cos, -1, 1))), np.maximum(*errs), depths[0], depths[1]


def pair_depths(a: int, b: int, kps, Ks, c2ws, cfg: TriangulationConfig):
    """Keypoints of frames ``a`` and ``b`` that match and triangulate well: indices into each frame's
    keypoints and the point's depth in each view, ``(idx_a_P, idx_b_P, z_a_P, z_b_P)``. Symmetric in a and
    b (mutual matches, Sampson distance, DLT and the larger reprojection error all are), so one call serves
    both frames."""
    empty = (np.zeros(0, dtype=np.int64),) * 2 + (np.zeros(0),) * 2
    (xa_N2, da_NC), (xb_M2, db_MC) = kps[a], kps[b]
    m = mutual_matches(da_NC, db_MC, cfg.min_cosine)
    if len(m) == 0:
        return empty
    xa, xb = xa_N2[m[:, 0]], xb_M2[m[:, 1]]
    F_33 = fundamental(Ks[a], invert_rigid(c2ws[a]), Ks[b], invert_rigid(c2ws[b]))
    m = m[sampson_px(F_33, xa, xb) <= cfg.max_epipolar_px]
    if len(m) == 0:
        return empty
    _, angle, err, z_a, z_b = triangulate_pair(Ks[a], c2ws[a], xa_N2[m[:, 0]], Ks[b], c2ws[b], xb_M2[m[:, 1]])
    good = (angle >= cfg.min_angle_deg) & (err <= cfg.max_reproj_px) & (z_a > 0) & (z_b > 0)
    return m[good, 0], m[good, 1], z_a[good], z_b[good]


def _agreed_points(i: int, kps, Ks, c2ws, depths: list[list[float]], cfg: TriangulationConfig) -> FramePoints:
    """Keypoints of frame ``i`` whose depth at least ``min_pairs`` neighbour pairs agree on (``depths``:
    per keypoint, the depths its pairs gave)."""
    keep, zs = [], []
    for k, ds in enumerate(depths):
        if len(ds) < cfg.min_pairs:
            continue
        z_med = float(np.median(ds))
        if np.sum(np.abs(np.asarray(ds) - z_med) <= cfg.agree * z_med) >= cfg.min_pairs:
            keep.append(k)
            zs.append(z_med)
    if not keep:
        return FramePoints(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, kps[i][1].shape[1]), np.float16))
    px = kps[i][0][keep]
    return FramePoints(px, backproject_depth(Ks[i], c2ws[i], px, np.asarray(zs)), kps[i][1][keep])


def keypoint_cells(pixels_M2: np.ndarray, h: int, w: int) -> np.ndarray:
    """``(h * w,)`` bool: the cells of the 8-px grid (cell (i, j) at pixel (8j, 8i), XFeat's) nearest to
    one of the pixels."""
    taken = np.zeros(h * w, dtype=bool)
    c = np.clip(np.round(np.asarray(pixels_M2) / STRIDE).astype(int), 0, [w - 1, h - 1]).reshape(-1, 2)
    taken[c[:, 1] * w + c[:, 0]] = True
    return taken


def spread_to_cells(points: FramePoints, K_33: np.ndarray, c2w_44: np.ndarray, height_px: int, width_px: int,
                    radius_px: float) -> FramePoints:
    """``points`` plus one point per cell of the 8-px grid (cell (i, j) at pixel (8j, 8i), XFeat's) that
    holds none of them but lies within ``radius_px`` of one: on the cell's ray at the nearest one's
    camera-frame depth.

    Why: an expert meets the depth targets it has and carries nothing of them over to the cells beside them
    (docs/results/LOG.md, "Where the depth bias lives"); the nearest keypoint's depth is wrong across depth
    edges (38 % of such cells over 10 % at 8 px on the default town), and the loss's L1 fits the targets'
    median, not their tail."""
    if radius_px <= 0 or len(points.pixels_M2) == 0:
        return points
    h, w = -(-height_px // STRIDE), -(-width_px // STRIDE)
    cells_N2 = cell_centers(h, w, 0.0).reshape(-1, 2).numpy().astype(np.float64)
    taken = keypoint_cells(points.pixels_M2, h, w)
    d_NM = np.linalg.norm(cells_N2[:, None] - points.pixels_M2[None], axis=2)
    near_N = d_NM.argmin(axis=1)
    keep = ~taken & (d_NM[np.arange(len(near_N)), near_N] <= radius_px)
    _, z_M = project_points(K_33, c2w_44, points.points_M3)
    px = cells_N2[keep]
    return FramePoints(np.concatenate([points.pixels_M2, px]),
                       np.concatenate([points.points_M3, backproject_depth(K_33, c2w_44, px, z_M[near_N[keep]])]),
                       points.descriptors_PC)


def triangulate_frames(images_HW3: list[np.ndarray], Ks_F33: list[np.ndarray], c2ws_F44: np.ndarray,
                       cfg: TriangulationConfig = TriangulationConfig()) -> list[FramePoints]:
    """Triangulated keypoints of every frame (images at the working resolution, ``Ks`` for them,
    camera-to-world poses)."""
    c2ws_F44 = np.asarray(c2ws_F44, dtype=np.float64)
    kps = detect(images_HW3, cfg)
    pairs = neighbour_pairs(c2ws_F44, cfg)
    pair_sets = [set(p) for p in pairs]
    # A pair both of whose frames list each other is matched once; its result waits for the later frame.
    waiting: dict[tuple[int, int], tuple] = {}
    out = []
    with Progress("triangulate", len(images_HW3)) as bar:
        for i in range(len(images_HW3)):
            depths: list[list[float]] = [[] for _ in range(len(kps[i][0]))]
            for j in pairs[i]:
                key = (min(i, j), max(i, j))
                res = waiting.pop(key, None)
                if res is None:
                    res = pair_depths(*key, kps, Ks_F33, c2ws_F44, cfg)
                    if j > i and i in pair_sets[j]:
                        waiting[key] = res
                idx_P, z_P = (res[0], res[2]) if i == key[0] else (res[1], res[3])
                for k, z in zip(idx_P.tolist(), z_P.tolist()):
                    depths[k].append(z)
            pts = _agreed_points(i, kps, Ks_F33, c2ws_F44, depths, cfg)
            out.append(spread_to_cells(pts, Ks_F33[i], c2ws_F44[i], *images_HW3[i].shape[:2], cfg.spread_px))
            bar.update_to(i + 1)
    n = np.array([len(p.pixels_M2) for p in out])
    log.info("triangulated %d %s over %d frames (median %d per frame)", n.sum(),
             "points (keypoints and the cells they spread to)" if cfg.spread_px > 0 else "keypoints", len(n),
             int(np.median(n)))
    return out
