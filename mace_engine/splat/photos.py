"""Splats of new photos: the Gaussian head ``mace splat`` trained, run on a localized photo at its localized
pose (``mace localize --splat-head``). Feed-forward, so a photo becomes one Gaussian per pixel (at the map's
working resolution) in a fraction of a second, in the map's world frame: no per-scene optimisation, unless
the photos' merged.ply is polished against them (``--polish-minutes``, opt-in)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from export.io import read_splats
from export.splats import SplatSet
from mace_engine.data import Frame
from mace_engine.errors import MaceError
from mace_engine.localize.localizer import Localizer
from mace_engine.progress import Progress
from mace_engine.splat.fusion import FusionConfig, seen_better_elsewhere
from mace_engine.splat.head import HEAD_FILE, GaussianHead, head_from_state_dict
from mace_engine.splat.merge import from_splat_set, merge_views, select, to_splat_set
from mace_engine.splat.metrics import psnr
from mace_engine.splat.polish import PolishConfig, polish_merged
from mace_engine.splat.train import render_view, view_gaussians
from mace_engine.splat.views import SplatView, ViewDepth, make_view


# Photos are fused only when asked (``--fuse-tolerance``): a few photos metres apart have no other photo to fill
# the gaps that dropping the coarser photo's Gaussians opens (fountain and fox: 0.1-0.8 dB lower, results log).
PHOTO_FUSION = FusionConfig(tolerance=0.0)


def load_head(path: Path, channels: int | None = None) -> GaussianHead:
    """The head in ``path`` (a ``gaussian_head.pt``, or the ``mace splat`` folder holding one), checked to
    take ``channels`` feature channels (the map's encoder) when given."""
    path = Path(path)
    file = path / HEAD_FILE if path.is_dir() else path
    if not file.is_file():
        raise MaceError(f"{file}: no Gaussian head there (give the folder `mace splat -o` wrote, or its {HEAD_FILE})")
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)  # never unpickle code from a file
    except Exception as e:  # corrupt, truncated, not a torch file
        raise MaceError(f"{file}: not a readable Gaussian head ({str(e).splitlines()[0][:160]})") from None
    if not isinstance(state, dict) or "stem.weight" not in state:  # e.g. a .mace map
        raise MaceError(f"{file}: not a Gaussian head (no head weights in it; `mace splat -o DIR` writes DIR/{HEAD_FILE})")
    try:
        head = head_from_state_dict(state)
    except (RuntimeError, KeyError) as e:  # layers missing or of other shapes
        raise MaceError(f"{file}: not a Gaussian head of this engine ({str(e).splitlines()[0][:160]})") from None
    if channels is not None and head.cfg.in_channels != channels:
        raise MaceError(f"{file}: the head takes {head.cfg.in_channels}-channel features, the map's encoder "
                        f"gives {channels}; train a head for this map's encoder with `mace splat`")
    return head


@torch.no_grad()
def photo_splats(head: GaussianHead, localizer: Localizer, frame: Frame, c2w_44: np.ndarray, expert: int,
                 meta: dict | None = None, feats_Chw: torch.Tensor | None = None) -> tuple[SplatSet, SplatView]:
    """One Gaussian per working-resolution pixel of ``frame``'s photo: centres on each pixel's ray at the
    depth of ``expert``'s scene coordinates, seen from ``c2w_44`` (camera-to-world, OpenCV axes, the pose
    that localized it); appearance and shape from the head. World frame of the map; ``meta`` goes into the
    file (unit, up). Also the photo as a view: its camera and depth (``depth_view()``), which
    ``merge_photo_files`` fuses the photos by and whose pixel width scales its voxel, and its photo, which
    ``polish_photo_merge`` fits the merge to. ``feats_Chw``: the photo's encoder features from localizing it
    (``LocalizeResult.feats_Chw``), so the encoder does not run twice."""
    view = make_view(localizer, frame, c2w_44, expert=expert, feats_Chw=feats_Chw)
    return to_splat_set(view_gaussians(head, view), meta), view


def polish_photo_merge(merged: SplatSet, views: list[SplatView], cfg: PolishConfig,
                       scored: int = 4) -> tuple[SplatSet, dict]:
    """The photos' merged set optimised against the photos themselves at their localized poses
    (``polish_merged``; opt-in, since it takes minutes where the rest takes a fraction of a second a photo),
    and poses.json's record of it: settings, steps, seconds, and the mean PSNR (dB) of the set rendered at up
    to ``scored`` of the photos (evenly spaced) before and after. There are no held-out photos: this fits
    the set to the photos given, as ``mace splat`` fits its to the mapping views."""
    record = {**dataclasses.asdict(cfg), "steps": 0}
    if not cfg.runs or not views:
        return merged, record
    from mace_engine.splat.pipeline import evenly  # here: pipeline imports this module (via photo_scores)

    sample = evenly(views, scored)
    g = from_splat_set(merged)
    before = _mean_psnr(g, sample)
    out, history = polish_merged(g, views, cfg)
    record.update(steps=len(history), s=history[-1]["t_s"] if history else 0.0, photos=len(views),
                  psnr_before=before, psnr_after=_mean_psnr(out, sample), n_before=len(g.opacities_N))
    return to_splat_set(out, merged.meta), record


@torch.no_grad()
def _mean_psnr(g, views: list[SplatView]) -> float:
    return float(np.mean([psnr(render_view(g, v).image_HW3.clamp(0, 1), v.image_3HW.permute(1, 2, 0)) for v in views]))


@torch.no_grad()
def merge_photo_files(files: list[Path], voxel: float, meta: dict | None = None, chunk: int = 4_000_000,
                      views: list[ViewDepth] | None = None, fusion: FusionConfig = PHOTO_FUSION) -> SplatSet:
    """The photos' splat files as one set. With ``views`` (file ``j``'s photo's camera and depth, as
    ``photo_splats`` gives them) each file first loses what another photo sees better (``fusion.py``). Then
    near-transparent Gaussians are dropped, and one Gaussian is kept per
    ``voxel``-wide cube (world units), the most opaque, earlier files winning ties (``merge_views``). Files
    are read until about ``chunk`` Gaussians wait, which are then merged into the set so far, so memory holds
    the merged set and one chunk, not every photo, and each merge sorts the set once a chunk, not once a
    photo. The result is the same as merging them all at once (a voxel keeps its maximum, whatever the
    grouping; fusion looks at one file and the photos' depths)."""
    if views is not None and len(views) != len(files):
        raise ValueError(f"{len(views)} photo depths for {len(files)} splat files")
    merged, pending, n_pending = None, [], 0
    with Progress("merge photo splats", len(files)) as bar:
        for i, f in enumerate(files):
            g = from_splat_set(read_splats(f)[0])
            pending.append(g if views is None else select(g, ~seen_better_elsewhere(g.means_N3, i, views, fusion)))
            n_pending += len(pending[-1].opacities_N)
            if n_pending >= chunk or i == len(files) - 1:
                merged = merge_views(([] if merged is None else [merged]) + pending, voxel)
                pending, n_pending = [], 0
            bar.update_to(i + 1)
    if merged is None:
        raise ValueError("no photo splats to merge")
    return to_splat_set(merged, meta)
