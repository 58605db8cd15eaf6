"""``mace splat``: mapping views -> trained Gaussian head -> per-view splats and merged.ply (the views fused,
merged by voxel, then polished), renders of input and held-out views, metrics. Held-out (test) frames are
rendered from the Gaussians of their ``nearest`` mapping views at their ground-truth poses."""
from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from export.io import write_splats
from mace_engine.atomic import atomic_dir
from mace_engine.data import Capture, Frame
from mace_engine.data.images import load_frame_image
from mace_engine.localize.localizer import Localizer
from mace_engine.progress import Progress
from mace_engine.render import Gaussians
from mace_engine.splat.head import HEAD_FILE, GaussianHead, GaussianHeadConfig
from mace_engine.splat.fusion import FusionConfig, fuse_views
from mace_engine.splat.merge import MERGED_FILE, concat_gaussians, merge_views, to_splat_set, voxel_size_m
from mace_engine.splat.metrics import mean_scores, psnr, ssim
from mace_engine.splat.photo_scores import render_score
from mace_engine.splat.polish import PolishConfig, polish_merged
from mace_engine.splat.train import SplatConfig, render_view, train_gaussian_head, view_gaussians
from mace_engine.splat.views import SplatView, make_view, nearest_poses

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SplatJob:
    train: SplatConfig = SplatConfig()
    max_views: int = 128  # mapping views used (evenly spaced)
    eval_views: int = 16  # input / held-out views scored
    nearest: int = 2
    write_views: int = 4  # per-view PLYs written
    voxel_px: float = 1.0
    merged_eval_views: int = 4  # at most this many of those also score merged.ply (large: slow to render)
    fusion: FusionConfig = FusionConfig()  # before the voxel merge: each surface kept from the view seeing it best
    polish: PolishConfig = PolishConfig()  # after it: the merged set optimised against the mapping views


def evenly(items: list, n: int) -> list:
    if n <= 0 or len(items) <= n:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, n).round()]


def nearest_views(frame: Frame, views: list[SplatView], k: int) -> list[int]:
    """Mapping views closest in position, with viewing direction as a tie-break (``nearest_poses``)."""
    return nearest_poses(frame.c2w_44, [v.c2w_44.numpy() for v in views], k)


def strip(photo_HW3: torch.Tensor, render_HW3: torch.Tensor) -> Image.Image:
    """photo | render | |error| x 4, side by side."""
    p, r = photo_HW3.numpy(), render_HW3.clamp(0, 1).numpy()
    err = np.clip(np.abs(p - r) * 4, 0, 1)
    return Image.fromarray((np.concatenate([p, r, err], axis=1) * 255).round().astype(np.uint8))


@torch.no_grad()
def score(head: GaussianHead, views: list[SplatView], localizer: Localizer, capture: Capture, job: SplatJob,
          out: Path) -> dict:
    scores = {"input_view": [], "heldout_view": []}
    for i, v in enumerate(evenly(views, job.eval_views)):
        o = render_view(view_gaussians(head, v), v)
        target = v.image_3HW.permute(1, 2, 0)
        scores["input_view"].append({"psnr": psnr(o.image_HW3, target), "ssim": ssim(o.image_HW3, target)})
        if i == 0:
            strip(target, o.image_HW3).save(out / "input_view.png")
    for i, f in enumerate(evenly(capture.split("test"), job.eval_views)):
        g = concat_gaussians([view_gaussians(head, views[j]) for j in nearest_views(f, views, job.nearest)])
        keep = []  # photo and render, for the strip
        scores["heldout_view"].append(render_score(g, f.c2w_44, *load_frame_image(f, localizer.map.short_side), keep))
        if i == 0:
            strip(*(torch.from_numpy(x) for x in keep)).save(out / "heldout_view.png")
    return {k: mean_scores(v) for k, v in scores.items()}


@torch.no_grad()
def score_merged(merged: Gaussians, views: list[SplatView], localizer: Localizer, capture: Capture, n: int) -> dict:
    """What a viewer of merged.ply sees: the merged set (the views' Gaussians fused, then one per voxel) rendered at
    ``n`` input views and ``n`` held-out frames, at their ground-truth poses. Unlike the per-view scores, each
    view here also shows the other views' Gaussians, wherever their depths put them."""
    inputs = []
    for v in evenly(views, n):
        pred, target = render_view(merged, v).image_HW3, v.image_3HW.permute(1, 2, 0)
        inputs.append({"psnr": psnr(pred, target), "ssim": ssim(pred, target)})
    held = [render_score(merged, f.c2w_44, *load_frame_image(f, localizer.map.short_side))
            for f in evenly(capture.split("test"), n)]
    return {"merged_input_view": mean_scores(inputs), "merged_heldout_view": mean_scores(held)}


def fusion_counts(cfg: FusionConfig, parts: list[Gaussians], fused: list[Gaussians]) -> dict:
    """metrics.json's record of the fusion: its settings, and Gaussians kept of all the views' Gaussians."""
    return {**dataclasses.asdict(cfg), "kept": sum(len(g.opacities_N) for g in fused),
            "of": sum(len(g.opacities_N) for g in parts)}


def polished(merged: Gaussians, views: list[SplatView], cfg: PolishConfig, scores) -> tuple[Gaussians, dict]:
    """``polish_merged`` and metrics.json's record of it: its settings, steps, seconds, the median share of the
    set a step's view drew (``drawn_median``: what a step costs), and the merged set's Gaussians and
    ``scores(merged)`` before it (metrics.json's ``n_gaussians`` and ``merged_*`` are after)."""
    if not cfg.runs:
        return merged, {**dataclasses.asdict(cfg), "steps": 0}
    before = {"n_gaussians": len(merged.opacities_N), **scores(merged)}
    out, history = polish_merged(merged, views, cfg)
    shares = sorted(h["n_drawn"] / max(1, before["n_gaussians"]) for h in history)
    return out, {**dataclasses.asdict(cfg), "steps": len(history), "s": history[-1]["t_s"] if history else 0.0,
                 "drawn_median": shares[len(shares) // 2] if shares else 0.0, "before": before}


def mapping_views(localizer: Localizer, capture: Capture, max_views: int) -> list[SplatView]:
    """``max_views`` evenly spaced mapping frames as splat views (photo, features, localizer points)."""
    frames = evenly(capture.split("train"), max_views)
    views = []
    with Progress("splat views", len(frames)) as bar:
        for i, f in enumerate(frames):
            views.append(make_view(localizer, f))
            bar.update_to(i + 1)
    return views


def run_splat(localizer: Localizer, capture: Capture, out_dir: Path, job: SplatJob = SplatJob(),
              views: list[SplatView] | None = None) -> dict:
    """``views``: the mapping views if the caller already built them (``mapping_views``)."""
    t_start = time.perf_counter()
    views = views if views is not None else mapping_views(localizer, capture, job.max_views)
    head = GaussianHead(GaussianHeadConfig(in_channels=views[0].feats_Chw.shape[0]))
    history = train_gaussian_head(head, views, job.train)
    with atomic_dir(out_dir) as tmp:
        (tmp / "views").mkdir()
        metrics = score(head, views, localizer, capture, job, tmp)
        meta = {"unit": capture.unit, "up": capture.up_axis()}  # recorded in the files: exports stand upright
        with torch.no_grad():
            parts = [view_gaussians(head, v) for v in views]
        for v, g in list(zip(views, parts))[:: max(1, len(views) // max(job.write_views, 1))][: job.write_views]:
            write_splats(tmp / "views" / f"{Path(v.name).stem}.ply", to_splat_set(g, meta))
        voxel = voxel_size_m(views, job.voxel_px)
        fused = fuse_views(parts, [v.depth_view() for v in views], job.fusion)
        n_scored = min(job.eval_views, job.merged_eval_views)
        merged, polish = polished(merge_views(fused, voxel), views, job.polish,
                                  lambda g: score_merged(g, views, localizer, capture, n_scored))
        write_splats(tmp / MERGED_FILE, to_splat_set(merged, meta))
        metrics.update(score_merged(merged, views, localizer, capture, n_scored))
        metrics.update({"train_s": history[-1]["t_s"] if history else 0.0, "steps": len(history),
                        "n_gaussians": len(merged.opacities_N), "n_gaussians_per_view": int(parts[0].opacities_N.numel()),
                        "views": len(views), "voxel_m": voxel, "fusion": fusion_counts(job.fusion, parts, fused),
                        "polish": polish, "total_s": time.perf_counter() - t_start,
                        "lpips": "unavailable (needs backbone weights; none can be downloaded here)"})
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=1))
        (tmp / "history.json").write_text(json.dumps(history))
        torch.save(head.state_dict(), tmp / HEAD_FILE)
    return metrics
