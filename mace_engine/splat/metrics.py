"""Image metrics on (H, W, 3) images in [0, 1]: PSNR (dB) and SSIM (Wang et al. 2004: Gaussian window 11,
sigma 1.5, K1 0.01, K2 0.03, via pytorch-msssim). LPIPS needs backbone weights that cannot be downloaded
here: it is reported as unavailable unless a weights file is given (not implemented yet)."""
from __future__ import annotations

import math

import torch
from pytorch_msssim import ssim as _ssim


def psnr(pred_HW3: torch.Tensor, target_HW3: torch.Tensor) -> float:
    mse = torch.mean((pred_HW3.clamp(0, 1).double() - target_HW3.double()) ** 2).item()
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def ssim(pred_HW3: torch.Tensor, target_HW3: torch.Tensor) -> float:
    a = pred_HW3.clamp(0, 1).permute(2, 0, 1)[None].float()
    b = target_HW3.permute(2, 0, 1)[None].float()
    return float(_ssim(a, b, data_range=1.0, size_average=True))


def dssim_loss(pred_HW3: torch.Tensor, target_HW3: torch.Tensor) -> torch.Tensor:
    """1 - SSIM, differentiable (the D-SSIM term of the splat loss)."""
    return 1.0 - _ssim(pred_HW3.permute(2, 0, 1)[None], target_HW3.permute(2, 0, 1)[None], data_range=1.0)
