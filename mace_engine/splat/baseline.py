"""The per-scene baseline: classic 3DGS optimisation of every Gaussian parameter with the same CPU
rasterizer, initialised from the same localizer points (each mapping view's per-pixel centres, merged
by voxel; colour from the photo, size from the pixel footprint, opacity 0.5), for the same wall-clock
budget as the head. Densification is not implemented (the budget on 2 cores is minutes)."""
from __future__ import annotations

import logging
import time

import torch

from export.sh import C0
from mace_engine.progress import Progress
from mace_engine.render import Gaussians, native
from mace_engine.splat.merge import merge_views
from mace_engine.splat.metrics import psnr
from mace_engine.splat.train import SplatConfig, one_cycle_lr, render_view, splat_loss
from mace_engine.splat.views import SplatView

log = logging.getLogger(__name__)


def init_from_views(views: list[SplatView], voxel_m: float, stride: int = 2) -> Gaussians:
    """Every ``stride``-th pixel of every view as a Gaussian (world frame), merged by voxel."""
    parts = []
    for v in views:
        W, H = v.size
        sel = torch.zeros(H, W, dtype=torch.bool)
        sel[::stride, ::stride] = True
        sel = sel.reshape(-1)
        n = int(sel.sum())
        footprint = (v.depth_HW.reshape(-1)[sel] / v.K_33[0, 0])[:, None] * stride
        rgb = v.image_3HW.reshape(3, -1).T[sel]
        parts.append(Gaussians(v.centres_N3()[sel], torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                               footprint.repeat(1, 3) * 0.7, torch.full((n,), 0.5), ((rgb - 0.5) / C0)[:, None]))
    return merge_views(parts, voxel_m, min_opacity=0.0)


def optimise_scene(init: Gaussians, views: list[SplatView], cfg: SplatConfig,
                   label: str = "3DGS baseline") -> tuple[Gaussians, list[dict]]:
    """Adam on means, quaternions, log scales, opacity logits and SH; learning rates in the spirit of the
    reference (positions scaled by the scene's median Gaussian scale). ``label``: the progress bar's. The
    quaternions come back unit length."""
    means = init.means_N3.clone().requires_grad_(True)
    quats = init.quats_N4.clone().requires_grad_(True)
    log_s = torch.log(init.scales_N3).clone().requires_grad_(True)
    logit_o = torch.logit(init.opacities_N.clamp(1e-4, 1 - 1e-4)).clone().requires_grad_(True)
    sh = init.sh_NK3.clone().requires_grad_(True)
    scale = float(init.scales_N3.median())
    groups = [{"params": [means], "lr": 0.5 * scale, "base": 0.5 * scale}, {"params": [quats], "lr": 1e-3, "base": 1e-3},
              {"params": [log_s], "lr": 5e-3, "base": 5e-3}, {"params": [logit_o], "lr": 5e-2, "base": 5e-2},
              {"params": [sh], "lr": 2.5e-3 / C0, "base": 2.5e-3 / C0}]
    # fused: one pass over each tensor, not one per term; on the town's 4.65M Gaussians 0.03-0.06 s a step, not 0.23-0.44
    opt = torch.optim.Adam(groups, fused=True)
    gen = torch.Generator().manual_seed(cfg.seed)
    native.available()  # a first build of the compiled renderer (about a minute) before the clock starts
    budget, history, t0 = 60.0 * cfg.minutes, [], time.perf_counter()

    def current() -> Gaussians:
        return Gaussians(means, quats, torch.exp(log_s), torch.sigmoid(logit_o), sh)

    with Progress(label, int(budget)) as bar:
        while len(history) < cfg.max_steps and time.perf_counter() - t0 < budget:
            # the one-cycle schedule runs over whichever budget ends first, the clock or the steps
            frac = max((time.perf_counter() - t0) / budget, len(history) / cfg.max_steps)
            for g in opt.param_groups:
                g["lr"] = g["base"] * one_cycle_lr(frac, cfg) / cfg.lr_max
            view = views[int(torch.randint(len(views), (1,), generator=gen))]
            out = render_view(current(), view)
            target = view.image_3HW.permute(1, 2, 0)
            loss = splat_loss(out.image_HW3, target, cfg.ssim_lambda)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            history.append({"t_s": time.perf_counter() - t0, "step": len(history) + 1, "loss": loss.item(),
                            "psnr": psnr(out.image_HW3.detach(), target), "n_drawn": out.n_visible})
            bar.update_to(min(int(history[-1]["t_s"]), int(budget)))
    g = current()
    # Adam moves the quaternions off the unit sphere (the rasterizer normalises them); splat files want unit ones
    unit_quats = g.quats_N4 / g.quats_N4.norm(dim=-1, keepdim=True)
    return Gaussians(*(t.detach() for t in (g.means_N3, unit_quats, g.scales_N3, g.opacities_N, g.sh_NK3))), history
