"""Fitting the Gaussian head by rendering: each step renders one mapping view from its own per-pixel
Gaussians and takes (1 - lambda) MSE + lambda D-SSIM against the photo. The budget is wall-clock
(``minutes``), with a one-cycle learning rate laid out over that time."""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import torch

from export.conventions import matrix_to_quat_wxyz
from export.sh import C0
from mace_engine.progress import Progress
from mace_engine.render import Gaussians, native, render
from mace_engine.splat.head import GaussianHead
from mace_engine.splat.metrics import dssim_loss, psnr
from mace_engine.splat.views import SplatView

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SplatConfig:
    minutes: float = 10.0
    max_steps: int = 1_000_000
    lr_start: float = 2e-4
    lr_max: float = 2e-3
    ssim_lambda: float = 0.2
    seed: int = 0


def quat_multiply(a_4: torch.Tensor, b_N4: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) Hamilton product a * b for one a and many b."""
    aw, ax, ay, az = a_4
    bw, bx, by, bz = b_N4.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def matrix_to_quat(R_33: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(matrix_to_quat_wxyz(R_33.double().numpy()), dtype=torch.float32)


def view_gaussians(head: GaussianHead, view: SplatView) -> Gaussians:
    """One Gaussian per pixel of ``view`` (world frame); rotations are predicted in the camera frame and
    turned into world ones with the view's camera-to-world rotation."""
    out = head(view.feats_Chw[None], view.image_3HW[None], view.logdepth_1hw[None])
    footprint_N1 = (view.depth_HW / view.K_33[0, 0]).reshape(-1, 1)  # metres per pixel at that depth
    quat_cam = out["quat"][0].reshape(4, -1).T
    q_c2w = matrix_to_quat(view.c2w_44[:3, :3])
    return Gaussians(view.centres_N3(), quat_multiply(q_c2w, quat_cam),
                     footprint_N1 * out["scale_factor"][0].reshape(3, -1).T, out["opacity"][0].reshape(-1),
                     ((out["color"][0].reshape(3, -1).T - 0.5) / C0)[:, None, :])


def render_view(g: Gaussians, view: SplatView, c2w_44: torch.Tensor | None = None, K_33: torch.Tensor | None = None,
                size: tuple[int, int] | None = None):
    W, H = size or view.size
    return render(g, view.c2w_44 if c2w_44 is None else c2w_44, view.K_33 if K_33 is None else K_33, W, H)


def splat_loss(pred_HW3: torch.Tensor, target_HW3: torch.Tensor, lam: float) -> torch.Tensor:
    return (1 - lam) * torch.mean((pred_HW3 - target_HW3) ** 2) + lam * dssim_loss(pred_HW3, target_HW3)


def one_cycle_lr(frac: float, cfg: SplatConfig) -> float:
    """One cycle over the time budget: linear warm-up for 20 %, cosine down to lr_start / 10."""
    if frac < 0.2:
        return cfg.lr_start + (cfg.lr_max - cfg.lr_start) * frac / 0.2
    f = (frac - 0.2) / 0.8
    return cfg.lr_start / 10 + (cfg.lr_max - cfg.lr_start / 10) * 0.5 * (1 + math.cos(math.pi * min(f, 1.0)))


def train_gaussian_head(head: GaussianHead, views: list[SplatView], cfg: SplatConfig) -> list[dict]:
    """Train in place; returns the history ``[{"t_s", "step", "loss", "psnr"}]`` (PSNR of the rendered
    training view at that step)."""
    gen = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr_start, weight_decay=1e-4)
    budget = 60.0 * cfg.minutes
    history = []
    native.available()  # a first build of the compiled renderer (about a minute) before the clock starts
    t0 = time.perf_counter()
    step = 0
    head.train()
    with Progress("splat head", int(budget)) as bar:
        while step < cfg.max_steps:
            elapsed = time.perf_counter() - t0
            if elapsed >= budget:
                break
            for group in opt.param_groups:
                group["lr"] = one_cycle_lr(elapsed / budget, cfg)
            view = views[int(torch.randint(len(views), (1,), generator=gen))]
            out = render_view(view_gaussians(head, view), view)
            target = view.image_3HW.permute(1, 2, 0)
            loss = splat_loss(out.image_HW3, target, cfg.ssim_lambda)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            history.append({"t_s": time.perf_counter() - t0, "step": step, "loss": loss.item(),
                            "psnr": psnr(out.image_HW3.detach(), target)})
            bar.update_to(min(int(history[-1]["t_s"]), int(budget)))
    head.eval()
    if history:
        log.info("splat head: %d steps in %.0f s, last PSNR %.2f dB", step, history[-1]["t_s"], history[-1]["psnr"])
    return history


