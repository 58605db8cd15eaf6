"""Front-to-back alpha compositing of depth-sorted splats at a set of pixels, with the reference
thresholds: a splat adds nothing where its alpha < 1/255 or beyond the 3-sigma cut-off, alpha is capped at
0.99, and a pixel stops once the transmittance would fall below 1e-4 (that splat not included).

Shared by the tiled fast path and the dense reference, so both composite exactly alike.
"""
from __future__ import annotations

import torch

from mace_engine.render.projection import CUTOFF_SIGMA

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def composite(pix_BP2: torch.Tensor, means_BG2: torch.Tensor, conics_BG3: torch.Tensor, opac_BG: torch.Tensor,
              colors_BGC: torch.Tensor, present_BG: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For B groups of P pixels and the G splats of each group, depth-sorted front to back (``present``
    marks real entries of padded groups). Returns colour (B, P, C) and final transmittance (B, P)."""
    d = pix_BP2[:, :, None, :] - means_BG2[:, None, :, :]  # (B, P, G, 2)
    dx, dy = d[..., 0], d[..., 1]
    a, b, c = conics_BG3[:, None, :, 0], conics_BG3[:, None, :, 1], conics_BG3[:, None, :, 2]
    maha2 = a * dx * dx + 2 * b * dx * dy + c * dy * dy
    alpha = torch.clamp_max(opac_BG[:, None, :] * torch.exp(-0.5 * maha2), ALPHA_MAX)
    keep = (alpha >= ALPHA_MIN) & (maha2 <= CUTOFF_SIGMA ** 2) & present_BG[:, None, :]
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    one_minus = 1.0 - alpha
    T_incl = torch.cumprod(one_minus, dim=-1)
    # a splat counts only while the transmittance after it stays >= T_MIN (monotone, so a prefix)
    alive = T_incl >= T_MIN
    alpha = torch.where(alive, alpha, torch.zeros_like(alpha))
    T_incl = torch.cumprod(1.0 - alpha, dim=-1)
    T_excl = torch.cat([torch.ones_like(T_incl[..., :1]), T_incl[..., :-1]], dim=-1)
    w = alpha * T_excl  # (B, P, G)
    color = torch.einsum("bpg,bgc->bpc", w, colors_BGC)
    return color, T_incl[..., -1]
