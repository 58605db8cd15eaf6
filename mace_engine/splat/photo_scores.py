"""How the splats of new photos hold up (``mace eval --splat-head``). Each localized frame of the evaluated
split is turned into splats as ``mace localize --splat-head`` turns a photo (at its localized pose, with the
expert that localized it), then rendered
- at its localized pose, against its photo: what the head reproduces of what it saw;
- at its ground-truth pose: the same, moved by the localization error;
and every frame (localized or not) is rendered *held out*, at its ground-truth pose, from the merge (fused
only if ``mace localize`` would fuse them) of its ``nearest`` other localized frames' splats (by ground-truth
position and direction), as ``mace splat`` scores its held-out views from their nearest mapping views. PSNR / SSIM over the whole frame at the map's
working resolution, and the share of pixels the splats cover (alpha > 0.5)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mace_engine.data import Capture
from mace_engine.data.images import load_frame_image
from mace_engine.localize.localizer import Localizer
from mace_engine.progress import Progress
from mace_engine.render import Gaussians, render
from mace_engine.splat.fusion import FusionConfig, fuse_views
from mace_engine.splat.head import GaussianHead
from mace_engine.splat.merge import merge_views
from mace_engine.splat.metrics import mean_scores, psnr, ssim
from mace_engine.splat.photos import PHOTO_FUSION
from mace_engine.splat.train import view_gaussians
from mace_engine.splat.views import ViewDepth, make_view, nearest_poses

KINDS = ("at_localized_pose", "at_true_pose", "held_out")


@dataclass(frozen=True)
class PhotoScoreConfig:
    nearest: int = 2  # other photos whose merged splats render a held-out frame
    voxel_px: float = 1.0  # their merge's voxel, in pixel widths at their median depth (as `mace localize`)
    fusion: FusionConfig = PHOTO_FUSION  # and their fusion before it (as `mace localize`: none unless asked)


@torch.no_grad()
def render_score(g: Gaussians, c2w_44: np.ndarray, image_HW3: np.ndarray, K_33: np.ndarray,
                 keep: list | None = None) -> dict:
    """``g`` rendered at ``c2w_44`` (camera-to-world, OpenCV axes) with ``K_33`` against ``image_HW3`` (uint8,
    at K's resolution; the order ``load_frame_image`` returns them in): PSNR (dB), SSIM, share of pixels covered. ``keep`` (a list) gets the photo and the
    render appended, float HW3 arrays in [0, 1]."""
    H, W = image_HW3.shape[:2]
    o = render(g, torch.as_tensor(c2w_44, dtype=torch.float32), torch.as_tensor(K_33, dtype=torch.float32), W, H)
    target = torch.as_tensor(np.ascontiguousarray(image_HW3), dtype=torch.float32) / 255
    pred = o.image_HW3.clamp(0, 1)
    if keep is not None:
        keep += [target.numpy(), pred.numpy()]
    return {"psnr": psnr(pred, target), "ssim": ssim(pred, target), "covered": float((o.alpha_HW > 0.5).float().mean())}


@torch.no_grad()
def score_photo_splats(head: GaussianHead, localizer: Localizer, capture: Capture, split: str, rows: list[dict],
                       cfg: PhotoScoreConfig = PhotoScoreConfig()) -> dict:
    """``rows``: ``evaluate``'s per-frame results for ``split``, in its frame order. Returns a summary (mean
    of each kind over the frames it applies to, with their count) and one row per frame. Holds every
    localized frame's Gaussians at once (about 56 bytes each: 0.5 GB for 120 frames of 76,800)."""
    frames = capture.split(split)
    if len(rows) != len(frames):
        raise ValueError(f"{len(rows)} results for the {len(frames)} frames of split {split!r}")
    made: dict[int, tuple[Gaussians, ViewDepth]] = {}  # frame index -> its splats, its camera and depth
    with Progress("photo splats", len(frames)) as bar:
        for i, (f, row) in enumerate(zip(frames, rows)):
            if row["localized"]:
                view = make_view(localizer, f, np.array(row["c2w"]), expert=row["expert"])
                made[i] = view_gaussians(head, view), view.depth_view()
            bar.update_to(i + 1)
    out = []
    with Progress("score photo splats", len(frames)) as bar:
        for i, (f, row) in enumerate(zip(frames, rows)):
            image, K = load_frame_image(f, localizer.map.short_side)
            r: dict = {"name": f.name}
            if i in made:
                r["at_localized_pose"] = render_score(made[i][0], np.array(row["c2w"]), image, K)
                r["at_true_pose"] = render_score(made[i][0], f.c2w_44, image, K)
            others = [j for j in made if j != i]
            if others:
                near = [others[n] for n in nearest_poses(f.c2w_44, [frames[j].c2w_44 for j in others], cfg.nearest)]
                voxel = cfg.voxel_px * float(np.median([made[j][1].pixel_width() for j in near]))
                fused = fuse_views([made[j][0] for j in near], [made[j][1] for j in near], cfg.fusion)
                r["held_out"] = {**render_score(merge_views(fused, voxel), f.c2w_44, image, K),
                                 "from": [frames[j].name for j in near]}
            out.append(r)
            bar.update_to(i + 1)
    summary = {k: mean_scores([r[k] for r in out if k in r], ("psnr", "ssim", "covered")) for k in KINDS}
    return {"summary": summary, "nearest": cfg.nearest, "voxel_px": cfg.voxel_px,
            "fuse_tolerance": cfg.fusion.tolerance, "frames": out}

