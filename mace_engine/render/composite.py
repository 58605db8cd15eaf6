"""Front-to-back alpha compositing of depth-sorted splats at a set of pixels, with the reference
thresholds: a splat adds nothing where its alpha < 1/255 or beyond the 3-sigma cut-off, alpha is capped at
0.99, and a pixel stops once the transmittance would fall below 1e-4 (that splat not included).

``composite`` is plain autograd, the reference the dense rasterizer uses; ``fused_composite`` computes the
same forward (``splat_alphas``, shared) with a hand-written backward, for the tiled fast path.
"""
from __future__ import annotations

import torch

from mace_engine.render.projection import CUTOFF_SIGMA

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def splat_alphas(pix_BP2: torch.Tensor, means_BG2: torch.Tensor, conics_BG3: torch.Tensor, opac_BG: torch.Tensor,
                 present_BG: torch.Tensor):
    """Each splat's alpha at each pixel, every threshold applied: (alpha (B, P, G), dx, dy, gauss, live).
    ``gauss`` = exp(-maha^2 / 2), ``live`` where alpha = opacity * gauss (kept, still alive, not capped);
    elsewhere alpha is a constant (0 or the cap)."""
    dx = pix_BP2[:, :, None, 0] - means_BG2[:, None, :, 0]  # (B, P, G)
    dy = pix_BP2[:, :, None, 1] - means_BG2[:, None, :, 1]
    a, b, c = conics_BG3[:, None, :, 0], conics_BG3[:, None, :, 1], conics_BG3[:, None, :, 2]
    maha2 = a * dx * dx + 2 * b * dx * dy + c * dy * dy
    gauss = torch.exp(-0.5 * maha2)
    raw = opac_BG[:, None, :] * gauss
    alpha = torch.clamp_max(raw, ALPHA_MAX)
    keep = (alpha >= ALPHA_MIN) & (maha2 <= CUTOFF_SIGMA ** 2) & present_BG[:, None, :]
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    # a splat counts only while the transmittance after it stays >= T_MIN (monotone, so a prefix)
    with torch.no_grad():
        keep = keep & (torch.cumprod(1.0 - alpha, dim=-1) >= T_MIN)
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    return alpha, dx, dy, gauss, keep & (raw <= ALPHA_MAX)


def _blend(alpha_BPG: torch.Tensor, colors_BGC: torch.Tensor):
    """Colour (B, P, C), final transmittance (B, P), and each splat's transmittance before it (B, P, G)."""
    T_incl = torch.cumprod(1.0 - alpha_BPG, dim=-1)
    T_excl = torch.cat([torch.ones_like(T_incl[..., :1]), T_incl[..., :-1]], dim=-1)
    color = torch.einsum("bpg,bgc->bpc", alpha_BPG * T_excl, colors_BGC)
    return color, T_incl[..., -1], T_excl


def composite(pix_BP2: torch.Tensor, means_BG2: torch.Tensor, conics_BG3: torch.Tensor, opac_BG: torch.Tensor,
              colors_BGC: torch.Tensor, present_BG: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For B groups of P pixels and the G splats of each group, depth-sorted front to back (``present``
    marks real entries of padded groups). Returns colour (B, P, C) and final transmittance (B, P)."""
    alpha = splat_alphas(pix_BP2, means_BG2, conics_BG3, opac_BG, present_BG)[0]
    color, T_final, _ = _blend(alpha, colors_BGC)
    return color, T_final


class _FusedComposite(torch.autograd.Function):
    """Saves only its inputs and recomputes the alphas in backward, so a chunk holds no (B, P, G)
    intermediates between the passes; the backward is the 3DGS one, vectorised over the splats."""

    @staticmethod
    def forward(ctx, pix, means, conics, opac, colors, present):
        alpha = splat_alphas(pix, means, conics, opac, present)[0]
        color, T_final, _ = _blend(alpha, colors)
        ctx.save_for_backward(pix, means, conics, opac, colors, present, T_final)
        return color, T_final

    @staticmethod
    def backward(ctx, g_color_BPC, g_T_BP):
        pix, means, conics, opac, colors, present, T_final = ctx.saved_tensors
        alpha, dx, dy, gauss, live = splat_alphas(pix, means, conics, opac, present)
        _, _, T_excl = _blend(alpha, colors)
        w = alpha * T_excl
        g_colors = torch.einsum("bpg,bpc->bgc", w, g_color_BPC)
        dot = torch.einsum("bpc,bgc->bpg", g_color_BPC, colors)  # dL/d(colour) . splat colour
        wd = w * dot
        after = wd.sum(-1, keepdim=True) - torch.cumsum(wd, dim=-1)  # what the splats behind contribute
        # C = sum_k alpha_k T_k c_k and T = prod (1 - alpha_k): d/d alpha_i = T_i c_i - (behind + T) / (1 - alpha_i)
        g_alpha = T_excl * dot - (after + g_T_BP[..., None] * T_final[..., None]) / (1.0 - alpha)
        g_raw = torch.where(live, g_alpha, torch.zeros_like(g_alpha))
        g_raw = g_raw * gauss  # now d/d opacity per pixel
        g_opac = g_raw.sum(1)
        g_m = -0.5 * g_raw * opac[:, None, :]  # d/d maha2
        a, b, c = conics[:, None, :, 0], conics[:, None, :, 1], conics[:, None, :, 2]
        gx, gy = g_m * dx, g_m * dy
        g_conics = torch.stack([(gx * dx).sum(1), 2 * (gx * dy).sum(1), (gy * dy).sum(1)], dim=-1)
        g_means = -2 * torch.stack([(a * gx + b * gy).sum(1), (b * gx + c * gy).sum(1)], dim=-1)
        return None, g_means, g_conics, g_opac, g_colors, None


def fused_composite(pix_BP2: torch.Tensor, means_BG2: torch.Tensor, conics_BG3: torch.Tensor, opac_BG: torch.Tensor,
                    colors_BGC: torch.Tensor, present_BG: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``composite`` with a hand-written backward (same values; gradients tested against autograd's)."""
    return _FusedComposite.apply(pix_BP2, means_BG2, conics_BG3, opac_BG, colors_BGC, present_BG)
