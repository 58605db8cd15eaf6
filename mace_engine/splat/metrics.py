"""Image metrics on (H, W, 3) images in [0, 1]: PSNR (dB) and SSIM (Wang et al. 2004: Gaussian window 11,
sigma 1.5, K1 0.01, K2 0.03, via pytorch-msssim). LPIPS needs backbone weights that cannot be downloaded
here: it is reported as unavailable unless a weights file is given (not implemented yet)."""
from __future__ import annotations

import math

import numpy as np
import torch
from pytorch_msssim import ssim as _ssim


def psnr(pred_HW3: torch.Tensor, target_HW3: torch.Tensor) -> float:
    mse = torch.mean((pred_HW3.clamp(0, 1).double() - target_HW3.double()) ** 2).item()
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def ssim(pred_HW3: torch.Tensor, target_HW3: torch.Tensor) -> float:
    a = pred_HW3.clamp(0, 1).permute(2, 0, 1)[None].float()
    b = target_HW3.permute(2, 0, 1)[None].float()
    return float(_ssim(a, b, data_range=1.0, size_average=True))


def mean_scores(scores: list[dict], keys: tuple[str, ...] = ("psnr", "ssim")) -> dict | None:
    """Each of ``keys``' mean over ``scores`` (one dict of metrics per view), with their count under "n";
    None for no views."""
    if not scores:
        return None
    return {**{k: float(np.mean([s[k] for s in scores])) for k in keys}, "n": len(scores)}


def dssim_loss(pred_HW3: torch.Tensor, target_HW3: torch.Tensor) -> torch.Tensor:
    """1 - SSIM, differentiable (the D-SSIM term of the splat loss)."""
    return 1.0 - _ssim(pred_HW3.permute(2, 0, 1)[None], target_HW3.permute(2, 0, 1)[None], data_range=1.0)
