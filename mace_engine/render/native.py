"""The compiled renderer: the fast path's projection and view cull (``native_project.cpp``), tile binning
(``native_bin.cpp``) and compositing (``native_composite.cpp``) in C++, one Gaussian, or one pixel along its tile's
list with an early stop, at a time, instead of torch's elementwise passes and padded (tiles, pixels, splats)
tensors. The torch code (``projection.project``, ``could_be_visible``, ``rasterize``) is the reference the tests
hold it to.

Built on first use with ``torch.utils.cpp_extension`` (a C++ compiler and ninja), and cached under
``TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``, a folder per torch and Python version. Where it cannot
be built, ``available()`` is False, the reason is logged once, and ``render`` runs in torch: the same images and
gradients, slower. ``MACE_NATIVE=0`` turns it off.
"""
from __future__ import annotations

import hashlib
import logging
import os
import sys
import time
from pathlib import Path

import torch

log = logging.getLogger(__name__)

_SOURCES = [Path(__file__).with_name(f"native_{part}.cpp") for part in ("bindings", "bin", "composite", "project")]
_HEADERS = [Path(__file__).with_name("native_constants.h")]
_module = None
_failed: str | None = None  # why it is not built (or, where it was built without OpenMP, why not with it)
_tried = False


def _load():
    global _module, _failed, _tried
    if _tried:
        return _module
    _tried = True
    if os.environ.get("MACE_NATIVE", "1") == "0":
        _failed = "MACE_NATIVE=0"
        return None
    from torch.utils.cpp_extension import load

    log.info("loading the compiled renderer (built on first use: about a minute, then cached)")
    # With OpenMP (both cores), else without (one core: a compiler without OpenMP, as Apple's clang)
    for openmp in (["-fopenmp"], []):
        try:
            _module = load(name="mace_native_render", sources=[str(p) for p in _SOURCES],
                           extra_cflags=["-O3", *openmp, headers_flag()], extra_ldflags=openmp,
                           build_directory=str(_build_directory()), verbose=False)
        except Exception as exc:  # no compiler, no ninja, a failed build: the torch path still draws
            _failed = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
            continue
        if not openmp:
            log.warning("the compiled renderer was built without OpenMP (%s): it runs on one core", _failed)
        else:
            _failed = None
        return _module
    log.warning("the compiled renderer could not be built (%s); rendering in torch, slower", _failed)
    return None


def headers_flag() -> str:
    """A define carrying a digest of the headers: torch rebuilds when the sources or the flags change, and it does
    not read the headers, so an edited threshold would otherwise keep the old build."""
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in _HEADERS)).hexdigest()[:16]
    return f"-DMACE_NATIVE_HEADERS={digest}"


#: A build lock older than this was left by a killed build (a build takes about a minute); torch would wait on it
#: for ever.
STALE_LOCK_S = 600


def _build_directory() -> Path:
    """Where the build is cached: torch's extensions root, a folder per torch and Python version (torch rebuilds
    when the sources change, not when torch does). A lock a killed build left is removed."""
    from torch.utils.cpp_extension import get_default_build_root

    root = Path(os.environ.get("TORCH_EXTENSIONS_DIR") or get_default_build_root())
    folder = root / f"mace-torch{torch.__version__}-py{sys.version_info.major}{sys.version_info.minor}" / "render"
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / "lock"
    if lock.exists() and time.time() - lock.stat().st_mtime > STALE_LOCK_S:
        log.warning("removing %s, left by a build that did not finish", lock)
        lock.unlink(missing_ok=True)
    return folder


def available() -> bool:
    """Whether the compiled renderer is built (building it on the first call)."""
    return _load() is not None


def why_not() -> str | None:
    """Why it is not available (None when it is, or before the first ``available()``; where it was built without
    OpenMP, why not with it)."""
    return _failed


class _NativeComposite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opac, colors, offsets, ids, width, height, tile):
        args = [t.detach().contiguous() for t in (means2d, conics, opac, colors)]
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
                                               last, g_image.contiguous(), g_T.contiguous())
        # summed here, not by the threads that wrote the rows, so it does not depend on how the tiles fell to them (a
        # C++ sum a splat at a time, over each splat's entries, measured no faster than index_add_: session 66)
        grads = torch.zeros(len(opac), per_entry.shape[1], dtype=per_entry.dtype).index_add_(0, ids, per_entry)
        return grads[:, 0:2], grads[:, 2:5], grads[:, 5], grads[:, 6:], None, None, None, None, None


def native_bin(means2d_N2: torch.Tensor, conics_N3: torch.Tensor, opacities_N: torch.Tensor, depths_N: torch.Tensor,
               valid_N: torch.Tensor, width: int, height: int, tile: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``rasterize.bin_tiles`` with its ellipse test, in C++: the valid splats' (tile, splat) entries sorted by
    tile, front to back within a tile (the depth order a stable radix sort, in the depths' own dtype), as tile
    offsets (tiles + 1) into splat ids (E). No gradient."""
    with torch.no_grad():
        order = _module.depth_order(depths_N.detach().contiguous(), valid_N.contiguous())
        return _module.bin_tiles(*(t.detach().float().contiguous() for t in (means2d_N2, conics_N3, opacities_N)),
                                 order, width, height, tile)


def native_composite(means2d_N2: torch.Tensor, conics_N3: torch.Tensor, opacities_N: torch.Tensor,
                     colors_NC: torch.Tensor, offsets_T: torch.Tensor, splat_E: torch.Tensor, width: int,
                     height: int, tile: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Colour (H, W, C) and final transmittance (H, W) of the entries ``native_bin`` gives (tile offsets and
    splat ids), float32 or float64 (one dtype), differentiable in the means, conics, opacities and colours. Call
    only where ``available()``."""
    return _NativeComposite.apply(means2d_N2, conics_N3, opacities_N, colors_NC, offsets_T, splat_E, width, height,
                                  tile)


class _NativeProject(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, w2c, K, width, height, constants):
        args = [t.detach().contiguous() for t in (means, quats, scales)]
        means2d, depths, conics, radii, valid = _module.project_forward(*args, w2c.detach(), K.detach(), width,
                                                                        height, *constants)
        ctx.save_for_backward(*args, w2c.detach(), K.detach())
        ctx.shape = (width, height, constants)
        ctx.mark_non_differentiable(radii, valid)
        return means2d, depths, conics, radii, valid

    @staticmethod
    def backward(ctx, g_means2d, g_depths, g_conics, _g_radii, _g_valid):
        means, quats, scales, w2c, K = ctx.saved_tensors
        width, height, constants = ctx.shape
        grads = [torch.zeros(shape, dtype=means.dtype) if g is None else g.contiguous()
                 for g, shape in ((g_means2d, (len(means), 2)), (g_depths, (len(means),)), (g_conics, (len(means), 3)))]
        g_means, g_quats, g_scales = _module.project_backward(means, quats, scales, w2c, K, width, height, *constants,
                                                              *grads)
        return g_means, g_quats, g_scales, None, None, None, None, None


def native_project(means_N3: torch.Tensor, quats_N4: torch.Tensor, scales_N3: torch.Tensor, w2c_44: torch.Tensor,
                   K_33: torch.Tensor, width: int, height: int, constants: tuple[float, float, float]):
    """``projection.project``'s outputs (means2d, depths, conics, radii, valid) from C++, float32 or float64,
    differentiable in the means, quaternions and scales (not the camera). ``constants``: the near plane, the
    low-pass (px^2) and the cut-off (sigmas), from ``projection``. Call only where ``available()``."""
    return _NativeProject.apply(means_N3, quats_N4, scales_N3, w2c_44, K_33, width, height, constants)


def native_could_be_visible(means_N3: torch.Tensor, scales_N3: torch.Tensor, w2c_44: torch.Tensor, K_33: torch.Tensor,
                            width: int, height: int, constants: tuple[float, float, float]) -> torch.Tensor:
    """``projection.could_be_visible``'s mask (N, bool) from C++, in one pass. ``constants`` as ``native_project``'s.
    Call only where ``available()``."""
    with torch.no_grad():
        return _module.could_be_visible(means_N3.detach().contiguous(), scales_N3.detach().contiguous(),
                                        w2c_44.detach(), K_33.detach(), width, height, *constants)
