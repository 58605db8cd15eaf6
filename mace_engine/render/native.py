"""The compiled compositor (``native_composite.cpp``): the fast path's tile compositing, one pixel at a time
along its tile's list with an early stop, instead of padded (tiles, pixels, splats) tensors.

Built on first use with ``torch.utils.cpp_extension`` (a C++ compiler and ninja; the build is cached by torch,
in ``TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``). Where it cannot be built, ``available()`` is
False, the reason is logged once, and the rasterizer composites in torch (``composite.fused_composite``): the
same image and gradients, slower. ``MACE_NATIVE=0`` turns it off.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import torch

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("native_composite.cpp")
_module = None
_failed: str | None = None


def _load():
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    if os.environ.get("MACE_NATIVE", "1") == "0":
        _failed = "MACE_NATIVE=0"
        return None
    try:
        from torch.utils.cpp_extension import load
        _module = load(name="mace_native_composite", sources=[str(_SOURCE)],
                       extra_cflags=["-O3", "-fopenmp"], extra_ldflags=["-fopenmp"], verbose=False)
    except Exception as exc:  # no compiler, no ninja, a failed build: the torch path still draws
        _failed = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
        log.warning("the compiled compositor could not be built (%s); compositing in torch, slower", _failed)
    return _module


def available() -> bool:
    """Whether the compiled compositor is built (building it on the first call)."""
    return _load() is not None


def why_not() -> str | None:
    """Why it is not available (None when it is, or before the first ``available()``)."""
    return _failed


class _NativeComposite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opac, colors, offsets, ids, width, height, tile):
        args = [t.detach().float().contiguous() for t in (means2d, conics, opac, colors)]
        image, T, last = _module.composite_forward(*args, offsets, ids, width, height, tile)
        ctx.save_for_backward(*args, offsets, ids, T, last)
        ctx.shape = (width, height, tile)
        return image, T

    @staticmethod
    def backward(ctx, g_image, g_T):
        means2d, conics, opac, colors, offsets, ids, T, last = ctx.saved_tensors
        width, height, tile = ctx.shape
        g_image = torch.zeros_like(T)[..., None].expand(*T.shape, colors.shape[1]) if g_image is None else g_image
        g_T = torch.zeros_like(T) if g_T is None else g_T
        per_entry = _module.composite_backward(means2d, conics, opac, colors, offsets, ids, width, height, tile, T,
                                               last, g_image.float().contiguous(), g_T.float().contiguous())
        grads = torch.zeros(len(opac), per_entry.shape[1], dtype=per_entry.dtype).index_add_(0, ids, per_entry)
        return grads[:, 0:2], grads[:, 2:5], grads[:, 5], grads[:, 6:], None, None, None, None, None


def native_bin(means2d_N2: torch.Tensor, conics_N3: torch.Tensor, opacities_N: torch.Tensor, depths_N: torch.Tensor,
               valid_N: torch.Tensor, width: int, height: int, tile: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``rasterize.bin_tiles`` with its ellipse test, in C++: the valid splats' (tile, splat) entries sorted by
    tile, front to back within a tile, as tile offsets (tiles + 1) into splat ids (E). No gradient."""
    with torch.no_grad():
        ids = torch.nonzero(valid_N).squeeze(1)
        order = ids[torch.argsort(depths_N[ids], stable=True)]
        return _module.bin_tiles(*(t.detach().float().contiguous() for t in (means2d_N2, conics_N3, opacities_N)),
                                 order.contiguous(), width, height, tile)


def native_composite(means2d_N2: torch.Tensor, conics_N3: torch.Tensor, opacities_N: torch.Tensor,
                     colors_NC: torch.Tensor, offsets_T: torch.Tensor, splat_E: torch.Tensor, width: int,
                     height: int, tile: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Colour (H, W, C) and final transmittance (H, W) of the entries ``native_bin`` gives (tile offsets and
    splat ids), float32, differentiable in the means, conics, opacities and colours. Call only where
    ``available()``."""
    return _NativeComposite.apply(means2d_N2, conics_N3, opacities_N, colors_NC, offsets_T, splat_E, width, height,
                                  tile)
