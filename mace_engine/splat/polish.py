"""Polishing merged.ply: minutes of per-scene 3DGS optimisation (every Gaussian parameter, the baseline's
optimiser and rasterizer) of the fused, merged set against the mapping views the head was trained on.

Why: each view's Gaussians render their own photo well (35-45 dB), but merged.ply, every view's Gaussians
together, only at 13-17 dB: whichever view's layer is in front shows, and no view's colours were fitted to
be seen with the others'. Optimising the merged set itself fits exactly that. It starts from the head's
Gaussians, not from the photos' pixels, so every step counts: on 2 CPU cores 5 minutes gain about 3.4 dB on
a small scene (the fountain, 196k Gaussians, 219 steps) but 0.8 dB on a big one (the fox, 1.1M, 94 steps).
Densification is not implemented: every pixel of every view already has a Gaussian."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from mace_engine.render import Gaussians
from mace_engine.splat.baseline import optimise_scene
from mace_engine.splat.merge import select
from mace_engine.splat.train import SplatConfig
from mace_engine.splat.views import SplatView

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PolishConfig:
    minutes: float = 5.0  # wall-clock budget; 0 writes the merged set as fused
    max_steps: int = 1_000_000  # a step renders one view; whichever of the two limits comes first
    ssim_lambda: float = 0.2  # loss (1 - λ)·MSE + λ·D-SSIM, as the head's
    min_opacity: float = 0.05  # pruned afterwards, as the merge prunes (nearly invisible, still in the file)
    seed: int = 0  # which view each step renders

    @property
    def runs(self) -> bool:
        """Whether there is any budget to polish with (both limits above 0)."""
        return self.minutes > 0 and self.max_steps > 0


def check_polish(cfg: PolishConfig) -> PolishConfig:
    if not (cfg.minutes >= 0 and math.isfinite(cfg.minutes)):  # NaN and inf included
        raise ValueError(f"the polish budget must be 0 or more minutes, got {cfg.minutes}")
    return cfg


def polish_merged(merged: Gaussians, views: list[SplatView], cfg: PolishConfig) -> tuple[Gaussians, list[dict]]:
    """``merged`` (world frame) optimised for ``cfg.minutes`` against ``views`` (their photos at their
    poses), then the Gaussians below ``cfg.min_opacity`` dropped (quaternions unit length). Returns ``(gaussians, history)``, the
    history as the baseline's (``[{"t_s", "step", "loss", "psnr"}]``); ``merged`` itself when there is no
    budget (``cfg.runs``)."""
    if not cfg.runs or len(merged.opacities_N) == 0:
        return merged, []
    g, history = optimise_scene(merged, views, SplatConfig(minutes=cfg.minutes, max_steps=cfg.max_steps,
                                                           ssim_lambda=cfg.ssim_lambda, seed=cfg.seed),
                                label="polish merged.ply")
    if len(history) < min(cfg.max_steps, len(views)):  # the clock stopped it before every view had a step
        # The default town's 4.94M Gaussians: 42 steps of 96 views in 5 minutes on 2 AVX2 cores, +0.12 dB.
        log.warning("polished %d Gaussians for only %d steps in %.1f minutes, fewer than the %d views: a view "
                    "rendered at most once gains little; give the polish more minutes (--polish-minutes), or 0 "
                    "to skip it", len(merged.opacities_N), len(history), cfg.minutes, len(views))
    return select(g, g.opacities_N >= cfg.min_opacity), history
