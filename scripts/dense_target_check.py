"""Denser depth targets than the keypoints' triangulation: two candidates, checked against a synthetic
scene's rendered depth before any training (a study; spread within R px is also the engine's
``TriangulationConfig.spread_px``, the same targets up to ties of equally near keypoints).

usage: python scripts/dense_target_check.py DATA [EVERY] ['{"min_cosine": 0.85, ...}']

The keypoint triangulation (``mace_engine/train/triangulate.py``) gives about a third of a frame's textured
cells a depth target; the experts' other cells keep the depth bias along their rays. For every EVERY-th
mapping frame (default 8) and its textured cells (grey-level spread >= 4, as the default buffer) without a
keypoint point, this prints how many more cells each candidate covers and its relative depth error:

- **spread**: the depth of the nearest triangulated keypoint in the image within R px (R = 8, 12, 16, 24),
  alone or only where the 3 nearest agree within 10 %;
- **epipolar**: XFeat's dense descriptor map (the keypoints' descriptors before sampling, stride 8), the
  cell's ray sampled at ``depths`` inverse depths projected into each triangulation neighbour and read
  bilinearly; the best cosine along the line, if high (``min_cosine``), unique (``margin`` over the best more
  than a cell away) and at a ``min_angle_deg`` triangulation angle, gives that pair's depth; the cell keeps
  the median where ``min_pairs`` neighbours agree within ``agree`` (EpipolarConfig fields, JSON).

Conventions: pixels in the OpenCV convention at the working resolution, poses camera-to-world with OpenCV
axes, depths camera-frame z in the capture's unit.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from export.conventions import backproject_depth, project_points
from mace_engine.data import load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.encoders.base import STRIDE, cell_centers
from mace_engine.encoders.texture import textured_cells
from mace_engine.progress import Progress
from mace_engine.train.mapping import working_short_side
from mace_engine.train.triangulate import (FramePoints, TriangulationConfig, keypoint_cells, neighbour_pairs,
                                           triangulate_frames)

from depth_check import depth_bins  # scripts/ is on sys.path when this script runs



@dataclass(frozen=True)
class EpipolarConfig:
    depths: int = 192              # inverse-depth hypotheses along each ray
    range_scale: float = 2.0       # hypotheses from the frame's nearest keypoint depth / this to its farthest * this
    min_cosine: float = 0.85       # descriptor similarity at the best hypothesis
    margin: float = 0.05           # best cosine minus the best one more than a cell away along the line
    min_angle_deg: float = 3.0     # triangulation angle at the best hypothesis
    min_pairs: int = 3             # neighbours whose depths agree
    agree: float = 0.05            # relative depth spread counted as agreement


def dense_descriptors(images_HW3: list[np.ndarray]) -> list[torch.Tensor]:
    """XFeat's unit descriptors per cell, ``(64, ceil(H/8), ceil(W/8))`` float16 per image (the encoder's
    features, cell (i, j) at pixel (8j, 8i))."""
    from mace_engine.encoders import make_encoder

    enc = make_encoder("xfeat")
    out = []
    with torch.no_grad(), Progress("descriptors", len(images_HW3)) as bar:
        for i, im in enumerate(images_HW3):
            x = torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).float()[None] / 255.0
            out.append(F.normalize(enc(x)[0], dim=0).half())
            bar.update_to(i + 1)
    return out


def _hypotheses(z_keypoints: np.ndarray, cfg: EpipolarConfig) -> torch.Tensor | None:
    """``(D,)`` depths, uniform in inverse depth over the frame's keypoint depths widened by ``range_scale``."""
    if len(z_keypoints) < 8:
        return None
    lo, hi = np.percentile(z_keypoints, [2, 98])
    inv_D = torch.linspace(cfg.range_scale / lo, 1.0 / (hi * cfg.range_scale), cfg.depths, dtype=torch.float64)
    return 1.0 / inv_D


def pair_search(desc_a_NC: torch.Tensor, rays_a_N3: torch.Tensor, c2w_a_44: np.ndarray, desc_b_CHW: torch.Tensor,
                K_b_33: np.ndarray, c2w_b_44: np.ndarray, z_D: torch.Tensor, offset_px: float,
                cfg: EpipolarConfig) -> torch.Tensor:
    """``(N,)`` depth (camera-frame z in view a) of each cell's match in view b, NaN where none is sure.

    ``rays_a_N3``: the cells' rays in a's camera frame with z = 1, so a hypothesis z is the point z * ray."""
    w2c_b = np.linalg.inv(c2w_b_44) @ c2w_a_44  # a's camera frame -> b's
    R = torch.from_numpy(w2c_b[:3, :3]); t = torch.from_numpy(w2c_b[:3, 3])
    K = torch.from_numpy(np.asarray(K_b_33, dtype=np.float64))
    cam_ND3 = z_D[None, :, None] * (rays_a_N3 @ R.T)[:, None, :] + t   # point in b's camera frame
    uvw_ND3 = cam_ND3 @ K.T
    px_ND2 = uvw_ND3[..., :2] / uvw_ND3[..., 2:].clamp(min=1e-9)
    _, h, w = desc_b_CHW.shape
    g_ND2 = (px_ND2 - offset_px) / STRIDE / torch.tensor([max(w - 1, 1), max(h - 1, 1)], dtype=torch.float64) * 2 - 1
    ok_ND = (cam_ND3[..., 2] > 1e-6) & (g_ND2.abs() <= 1).all(dim=-1)
    samp_CND = F.grid_sample(desc_b_CHW.float()[None], g_ND2.float()[None], mode="bilinear",
                             align_corners=True)[0]
    score_ND = torch.einsum("cnd,nc->nd", samp_CND, desc_a_NC.float()) / samp_CND.norm(dim=0).clamp(min=1e-6)
    score_ND = torch.where(ok_ND, score_ND, torch.full_like(score_ND, -2.0))
    best_N = score_ND.argmax(dim=1)
    n = torch.arange(len(best_N))
    s0 = score_ND[n, best_N]
    # Unique: nothing as good more than one cell away along the line (a repeated texture would be).
    far_ND = (px_ND2 - px_ND2[n, best_N][:, None]).norm(dim=-1) > STRIDE
    second_N = torch.where(far_ND, score_ND, torch.full_like(score_ND, -2.0)).max(dim=1).values
    inner = (best_N > 0) & (best_N < len(z_D) - 1)
    sm = score_ND[n, (best_N - 1).clamp(min=0)]; sp = score_ND[n, (best_N + 1).clamp(max=len(z_D) - 1)]
    # Sub-sample peak: a parabola through the three scores around the best, in inverse depth.
    curv = sm - 2 * s0 + sp
    delta = torch.where(inner & (curv < 0), 0.5 * (sm - sp) / curv.clamp(max=-1e-9), torch.zeros_like(s0)).clamp(-0.5, 0.5)
    inv_D = 1.0 / z_D
    step = inv_D[1] - inv_D[0]
    z_N = 1.0 / (inv_D[best_N] + delta.double() * step)
    # The triangulation angle at that depth, between the rays from a's and b's centres.
    pa_N3 = z_N[:, None] * rays_a_N3
    cb_3 = torch.from_numpy(np.linalg.inv(w2c_b)[:3, 3])  # b's centre in a's camera frame
    cos = torch.nn.functional.cosine_similarity(pa_N3, pa_N3 - cb_3, dim=1)
    angle_N = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
    good = (ok_ND[n, best_N] & inner & (s0 >= cfg.min_cosine) & (s0 - second_N >= cfg.margin)
            & (angle_N >= cfg.min_angle_deg) & (z_N > 0))
    return torch.where(good, z_N, torch.full_like(z_N, float("nan")))


def _agreed(z_PN: torch.Tensor, cfg: EpipolarConfig) -> torch.Tensor:
    """``(N,)`` median depth over the pairs (rows) where at least ``min_pairs`` agree with it, else NaN."""
    med_N = torch.nanmedian(z_PN, dim=0).values
    close = ((z_PN - med_N).abs() <= cfg.agree * med_N) & torch.isfinite(z_PN)
    return torch.where(close.sum(dim=0) >= cfg.min_pairs, med_N, torch.full_like(med_N, float("nan")))


def epipolar_depths(a: int, desc, Ks, c2ws, pairs, z_kp: np.ndarray, cfg: EpipolarConfig) -> np.ndarray:
    """``(h * w,)`` depth of each of frame a's cells by the epipolar search, NaN where none is agreed."""
    d_CHW = desc[a]
    _, h, w = d_CHW.shape
    z_D = _hypotheses(z_kp, cfg)
    if z_D is None or len(pairs[a]) < cfg.min_pairs:
        return np.full(h * w, np.nan)
    px_N2 = cell_centers(h, w, 0.0).reshape(-1, 2).double()  # XFeat's cells: offset 0
    rays_N3 = torch.cat([px_N2, torch.ones(len(px_N2), 1, dtype=torch.float64)], dim=1) @ torch.from_numpy(
        np.linalg.inv(Ks[a])).T
    desc_a_NC = d_CHW.reshape(d_CHW.shape[0], -1).T
    z_PN = torch.stack([pair_search(desc_a_NC, rays_N3, c2ws[a], desc[b], Ks[b], c2ws[b], z_D, 0.0, cfg)
                        for b in pairs[a]])
    return _agreed(z_PN, cfg).numpy()


def spread_depths(cells_N2: np.ndarray, kp_px_M2: np.ndarray, kp_z_M: np.ndarray, radius_px: float,
                  agree: float | None) -> np.ndarray:
    """``(N,)`` the nearest keypoint's depth within ``radius_px`` of each cell centre (or, with ``agree``, the
    median of the 3 nearest where all lie within the radius and agree that closely), NaN elsewhere."""
    if len(kp_z_M) < 3:
        return np.full(len(cells_N2), np.nan)
    d_NM = np.linalg.norm(cells_N2[:, None] - kp_px_M2[None], axis=2)
    o_N3 = np.argsort(d_NM, axis=1)[:, :3]
    dn_N3, zn_N3 = np.take_along_axis(d_NM, o_N3, 1), kp_z_M[o_N3]
    if agree is None:
        return np.where(dn_N3[:, 0] <= radius_px, zn_N3[:, 0], np.nan)
    ok = (dn_N3[:, 2] <= radius_px) & (zn_N3.max(1) - zn_N3.min(1) <= agree * zn_N3.min(1))
    return np.where(ok, np.median(zn_N3, axis=1), np.nan)


def extra_targets(kind: dict, images, Ks, c2ws, kp, cfg: EpipolarConfig = EpipolarConfig()) -> list:
    """Per frame, ``kp``'s FramePoints plus world points for the cells without a keypoint target:
    ``{"kind": "epipolar"}`` or ``{"kind": "spread", "radius_px": R}`` (``scripts/region_sweep.py``'s
    ``dense`` key trains on them)."""
    pairs = neighbour_pairs(c2ws, TriangulationConfig()) if kind["kind"] == "epipolar" else None
    desc = dense_descriptors(images) if pairs is not None else None
    out = []
    for a, im in enumerate(images):
        h, w = -(-im.shape[0] // STRIDE), -(-im.shape[1] // STRIDE)
        cells_N2 = cell_centers(h, w, 0.0).reshape(-1, 2).numpy().astype(np.float64)
        _, z_kp = project_points(Ks[a], c2ws[a], kp[a].points_M3) if len(kp[a].points_M3) else (None, np.zeros(0))
        if pairs is not None:
            z_N = epipolar_depths(a, desc, Ks, c2ws, pairs, z_kp, cfg)
        else:
            z_N = spread_depths(cells_N2, kp[a].pixels_M2, z_kp, float(kind["radius_px"]), kind.get("agree"))
        z_N[keypoint_cells(kp[a].pixels_M2, h, w)] = np.nan  # the keypoint's own target stays
        keep = np.isfinite(z_N)
        px = cells_N2[keep]
        out.append(FramePoints(np.concatenate([kp[a].pixels_M2, px]),
                               np.concatenate([kp[a].points_M3, backproject_depth(Ks[a], c2ws[a], px, z_N[keep])])))
    n = np.array([len(p.pixels_M2) - len(q.pixels_M2) for p, q in zip(out, kp)])
    print(f"{kind}: {int(np.median(n))} more target cells per frame (median)")
    return out


def report(name: str, z_pred: np.ndarray, z_true: np.ndarray, n_cells: int) -> None:
    ok = np.isfinite(z_pred) & (z_true > 0)
    r, z = z_pred[ok] / z_true[ok], z_true[ok]
    e = np.abs(r - 1)
    bins = {label: round(float(np.median(r[s])), 3) for label, s in depth_bins(z)}
    print(f"{name}: +{100 * ok.sum() / n_cells:.1f} % of the textured cells without a keypoint target; "
          f"error median {100 * np.median(e):.1f} %, 90th pct {100 * np.percentile(e, 90):.0f} %, "
          f"over 10 % {100 * np.mean(e > 0.1):.0f} %; ratio per true-depth bin {bins}" if ok.any() else f"{name}: none")


def main() -> None:
    data = Path(sys.argv[1]).expanduser()
    every = int(sys.argv[2]) if len(sys.argv) > 2 else 8
    cfg = replace(EpipolarConfig(), **(json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}))
    frames = load_capture(data).split("train")
    loaded = [load_frame_image(f, working_short_side(frames, 480)) for f in frames]
    images, Ks = [im for im, _ in loaded], [K for _, K in loaded]
    c2ws = np.stack([f.c2w_44 for f in frames])
    tri = TriangulationConfig()
    kp = triangulate_frames(images, Ks, c2ws, tri)
    pairs = neighbour_pairs(c2ws, tri)
    t0 = time.perf_counter()
    desc = dense_descriptors(images)
    picks = list(range(0, len(frames), every))
    z_true, z_epi, z_spread, n_cells = [], [], {}, 0
    spreads = [(r, a) for r in (8, 12, 16, 24) for a in (None, 0.1)]
    for a in picks:
        h, w = desc[a].shape[1:]
        tex_N = textured_cells(images[a], 0.0, 4.0).numpy()[:h, :w].reshape(-1)
        cells_N2 = cell_centers(h, w, 0.0).reshape(-1, 2).numpy().astype(np.float64)
        _, z_kp = project_points(Ks[a], c2ws[a], kp[a].points_M3) if len(kp[a].points_M3) else (None, np.zeros(0))
        sel = tex_N & ~keypoint_cells(kp[a].pixels_M2, h, w)
        depth_HW = np.load(data / "train" / "depth" / (Path(frames[a].name).stem + ".npy"))
        u = np.clip(cells_N2[sel, 0].astype(int), 0, depth_HW.shape[1] - 1)
        v = np.clip(cells_N2[sel, 1].astype(int), 0, depth_HW.shape[0] - 1)
        z_true.append(depth_HW[v, u])
        n_cells += int(sel.sum())
        z_epi.append(epipolar_depths(a, desc, Ks, c2ws, pairs, z_kp, cfg)[sel])
        for r, ag in spreads:
            z_spread.setdefault((r, ag), []).append(spread_depths(cells_N2[sel], kp[a].pixels_M2, z_kp, r, ag))
    zt = np.concatenate(z_true)
    print(f"{len(picks)} frames, {n_cells / len(picks):.0f} textured cells per frame without a keypoint target; "
          f"{time.perf_counter() - t0:.0f} s")
    report(f"epipolar {json.dumps(cfg.__dict__)}", np.concatenate(z_epi), zt, n_cells)
    for (r, ag), zs in z_spread.items():
        report(f"spread {r} px" + (f", 3 nearest agree within {ag:g}" if ag else ""), np.concatenate(zs), zt, n_cells)


if __name__ == "__main__":
    main()
