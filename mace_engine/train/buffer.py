"""The training buffer: encoder features of sampled cells of augmented mapping views, with their target
pixel, and per view the world-to-camera pose and K (stored once per view, not per cell).

Features are stored in fp16. A cell is kept only when its whole 8x8 block lies inside the source image
after augmentation, and (``min_cell_std`` > 0) when it sees texture (``encoders.texture``). Given the
mapping frames' triangulated keypoints (``train.triangulate``), a cell also gets the world point of the
keypoint nearest its centre (within half a stride) as a depth target, NaN where it has none.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from export.conventions import invert_rigid, project_points_w2c
from mace_engine.data import Frame
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import Encoder, cell_centers
from mace_engine.encoders.base import STRIDE
from mace_engine.encoders.texture import textured_cells
from mace_engine.progress import Progress
from mace_engine.train.augment import AugmentConfig, augment

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BufferConfig:
    size: int = 2_000_000          # cells; ACE uses 8M (GPU). See the README for the trade-off.
    short_side: int = 480  # an upper bound: photos smaller than this are used as they are (see build_map)
    max_passes: int = 200          # cap on augmented passes over the mapping images
    augment: AugmentConfig = AugmentConfig()
    batch_views: int = 4
    #: Skip cells whose 8x8 window has a grey-level spread (0..255) under this; 0 keeps every cell. The
    #: localizer skips the same cells (a map records it). One region's expert of the default town (2400
    #: iterations, no noise), its queries: every cell 99 cm / 3.2 deg, 44 % localized; >= 2: 65 cm / 1.7 deg,
    #: >= 4: 59 cm / 1.3 deg, both 100 % localized. Real photos' noise keeps almost every cell above 4.
    min_cell_std: float = 4.0


@dataclass
class TrainingBuffer:
    feats_NC: torch.Tensor      # fp16
    pixel_N2: torch.Tensor      # float32, target pixel (OpenCV convention) in the augmented view
    view_N: torch.Tensor        # int64, index into the per-view tables
    w2c_V34: torch.Tensor       # float32, world-to-camera of each augmented view
    K_V33: torch.Tensor         # float32
    frame_V: torch.Tensor       # int64, index of the source frame of each view
    target_N3: torch.Tensor | None = None  # float32 world point of a triangulated keypoint, NaN: none

    def __len__(self) -> int:
        return self.feats_NC.shape[0]

    def memory_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in
                   (self.feats_NC, self.pixel_N2, self.view_N, self.w2c_V34, self.K_V33, self.frame_V, self.target_N3)
                   if t is not None)


def load_images(frames: list[Frame], short_side: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(image_HW3, K_33, w2c_44) per frame at the working resolution."""
    out = []
    with Progress("load images", len(frames)) as bar:
        for i, f in enumerate(frames):
            image, K = load_frame_image(f, short_side)
            out.append((image, K, invert_rigid(f.c2w_44)))
            bar.update_to(i + 1)
    return out


def to_tensor(image_HW3: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(image_HW3).permute(2, 0, 1).float().div_(255.0)


def valid_cells(mask_HW: np.ndarray) -> torch.Tensor:
    """``(h, w)`` bool: the cell's whole 8x8 block is inside the image and the source."""
    m = torch.from_numpy(mask_HW.astype(np.float32))[None, None]
    H, W = mask_HW.shape
    m = F.pad(m, (0, (-W) % STRIDE, 0, (-H) % STRIDE), value=0.0)
    return (-F.max_pool2d(-m, STRIDE))[0, 0] > 0.5


def cell_targets(points_M3: np.ndarray, K_33: np.ndarray, w2c_44: np.ndarray, h: int, w: int,
                 offset_px: float) -> torch.Tensor:
    """``(h * w, 3)`` world points assigned to a view's cells: each projected point goes to the cell whose
    centre is nearest, the nearest point winning where several share a cell; NaN where none."""
    out_hw3 = np.full((h, w, 3), np.nan, dtype=np.float32)
    if len(points_M3):
        with np.errstate(divide="ignore", invalid="ignore"):  # z <= 0: dropped just below
            px_M2, z_M = project_points_w2c(K_33, w2c_44, points_M3)
        front = z_M > 1e-9
        px_M2 = px_M2[front]
        cell_M2 = np.round((px_M2 - offset_px) / STRIDE).astype(np.int64)
        inside = (cell_M2[:, 0] >= 0) & (cell_M2[:, 0] < w) & (cell_M2[:, 1] >= 0) & (cell_M2[:, 1] < h)
        dist_M = np.abs(px_M2 - (cell_M2 * STRIDE + offset_px)).sum(axis=1)
        order = np.argsort(-dist_M[inside])  # farthest first, so the nearest point is written last
        c = cell_M2[inside][order]
        out_hw3[c[:, 1], c[:, 0]] = points_M3[front][inside][order]
    return torch.from_numpy(out_hw3.reshape(-1, 3))


def build_buffer(encoder: Encoder, frames: list[Frame], cfg: BufferConfig, seed: int = 0,
                 images=None, points_F: list | None = None) -> TrainingBuffer:
    """``points_F``: per frame, ``train.triangulate.FramePoints`` (world points) for the cells' depth
    targets; None: no targets. The views and cell orders draw from generators seeded by ``seed`` alone, not
    torch's global one: the same seed gives the same buffer whatever ran before in the process."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    images = images if images is not None else load_images(frames, cfg.short_side)
    feats, pixels, views, targets = [], [], [], []
    w2cs, Ks, frame_ids = [], [], []
    n = 0
    passes = 0
    with Progress("buffer", cfg.size) as bar:
        while n < cfg.size and passes < cfg.max_passes:
            passes += 1
            for idx in rng.permutation(len(frames)):
                image, K, w2c = images[idx]
                v = augment(image, K, w2c, cfg.augment, rng)
                f_CHW = encoder(to_tensor(v.image_HW3)[None])[0]
                keep_hw = valid_cells(v.mask_HW) & textured_cells(v.image_HW3, encoder.cell_offset_px, cfg.min_cell_std)
                h, w = keep_hw.shape
                f_CHW = f_CHW[:, :h, :w]
                px_hw2 = cell_centers(h, w, encoder.cell_offset_px)
                sel = keep_hw.reshape(-1)
                f_NC = f_CHW.reshape(f_CHW.shape[0], -1).T[sel]
                take = min(len(f_NC), cfg.size - n)
                perm = torch.randperm(len(f_NC), generator=gen)[:take]
                feats.append(f_NC[perm].half())
                pixels.append(px_hw2.reshape(-1, 2)[sel][perm])
                views.append(torch.full((take,), len(w2cs), dtype=torch.int64))
                if points_F is not None:
                    tgt_N3 = cell_targets(points_F[idx].points_M3, v.K_33, v.w2c_44, h, w, encoder.cell_offset_px)
                    targets.append(tgt_N3[sel][perm])
                w2cs.append(torch.from_numpy(v.w2c_44[:3, :4]).float())
                Ks.append(torch.from_numpy(v.K_33).float())
                frame_ids.append(int(idx))
                n += take
                bar.update_to(n)
                if n >= cfg.size:
                    break
    buf = TrainingBuffer(torch.cat(feats), torch.cat(pixels), torch.cat(views), torch.stack(w2cs),
                         torch.stack(Ks), torch.tensor(frame_ids, dtype=torch.int64),
                         torch.cat(targets) if points_F is not None else None)
    log.info("training buffer: %d cells from %d augmented views (%d passes), %.1f MB",
             len(buf), len(w2cs), passes, buf.memory_bytes() / 1e6)
    if buf.target_N3 is not None:
        log.info("triangulated depth targets on %.1f %% of the cells",
                 100 * torch.isfinite(buf.target_N3[:, 0]).float().mean().item())
    return buf
