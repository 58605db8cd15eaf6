"""``mace bench raster``: forward + backward time of the CPU rasterizer, float32, in one run: the fast
path (ellipse binning, pruning, hand-written backward) against the plain one (3-sigma squares, every
pair composited, autograd's backward), which draws the same image, and the fast path compiled (projection,
binning and compositing in C++, ``render.native``: what renders wherever it is built) against it in torch.

The scenes: every pixel back-projected onto a slanted wall 4..8 m away, each Gaussian about a pixel and a
half wide (the head's footprint), random colours; the loss is an L1 to a random image.
- 1 layer, opacity 0.7: one Gaussian per pixel, the splat head's output for one view.
- 8 layers 5 cm apart, opacity 0.97: about what a merged, fused scene puts behind each pixel (the fox's
  merged.ply: 1.1M Gaussians for a 427x240 view, median opacity 0.97), the set ``mace splat`` polishes.
- ``outside`` = F: F more copies of the scene beside the view, out of it, as a big scene's merged set is to one
  of its views (the default town's: 4.9M Gaussians, 76,800 pixels a view). There the fast path with its view
  cull is timed against the same path without it (the plain path is not run)."""
from __future__ import annotations

import platform
import time

import torch

from mace_engine.render.rasterize import NATIVE_TILE
from mace_engine.render import Gaussians, native, render

RESOLUTIONS = ((160, 120), (320, 240), (640, 480))
LAYERS = (1, 8)


def wall_scene(width: int, height: int, seed: int = 0, layers: int = 1, outside: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij")
    parts = []
    for layer in range(layers):
        # later layers sit behind and half a pixel off, so their footprints interleave
        uu, vv = u + 0.5 * (layer % 2), v + 0.5 * ((layer // 2) % 2)
        z = 4.0 + 4.0 * uu / width + 0.05 * layer  # slanted wall
        parts.append(torch.stack([(uu - K[0, 2]) / f * z, (vv - K[1, 2]) / f * z, z], -1).reshape(-1, 3))
    wall = torch.cat(parts)
    # copies beside the view, alternately left and right, 12 m apart: the view is 10 m wide at the wall's back
    shifts = [12.0 * (k // 2 + 1) * (1 if k % 2 == 0 else -1) for k in range(outside)]
    means = torch.cat([wall] + [wall + torch.tensor([dx, 0.0, 0.0]) for dx in shifts])
    n = means.shape[0]
    scales = (0.75 * means[:, 2:3] / f).repeat(1, 3) * (0.8 + 0.4 * torch.rand(n, 3, generator=g))
    quats = torch.randn(n, 4, generator=g)
    sh = torch.randn(n, 1, 3, generator=g) * 0.5
    opacity = 0.7 if layers == 1 else 0.97
    return Gaussians(means, quats, scales, torch.full((n,), opacity), sh), K, torch.rand(height, width, 3, generator=g)


def time_step(width: int, height: int, reps: int = 3, tile: int = 4, layers: int = 1, fast: bool = True,
              outside: int = 0, cull: bool = True, compiled: bool | None = None) -> dict:
    g, K, target = wall_scene(width, height, layers=layers, outside=outside)
    params = [g.means_N3, g.quats_N4, g.scales_N3, g.opacities_N, g.sh_NK3]
    for p in params:
        p.requires_grad_(True)
    c2w = torch.eye(4)

    def step():
        t0 = time.perf_counter()
        out = render(g, c2w, K, width, height, tile=tile, fast=fast, cull=cull, compiled=compiled)
        loss = (out.image_HW3 - target).abs().mean()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        for p in params:
            p.grad = None
        return t1 - t0, t2 - t1, loss.item()

    step()  # warm-up
    fw, bw, loss = zip(*[step() for _ in range(reps)])
    if compiled is None:
        compiled = fast and native.available()
    path = ("compiled" if compiled else "fast") + ("" if cull else ", no cull") if fast else "plain"
    tile = NATIVE_TILE if compiled else tile
    return {"width": width, "height": height, "layers": layers, "outside": outside, "gaussians": len(g.opacities_N),
            "tile": tile, "path": path, "forward_s": min(fw), "backward_s": min(bw),
            "total_s": min(a + b for a, b in zip(fw, bw)), "loss": loss[0]}


#: The plain path keeps every (pixel, splat) intermediate for autograd: 6.1 GB for 614k Gaussians at 320x240
#: (8 layers), and 640x480 with 8 layers (2.5M) was killed for memory on a 24 GB machine. Above this, only
#: the fast path runs.
PLAIN_MAX_GAUSSIANS = 1_000_000


def _same_image(a: dict, b: dict, what: str) -> None:
    """Two timed rows drew the same image: their losses agree to float32 rounding."""
    if abs(a["loss"] - b["loss"]) > 1e-5 * max(1.0, abs(a["loss"])):
        raise AssertionError(f"{what}: loss {b['loss']} vs {a['loss']}")


def _compiled_row(w: int, h: int, reps: int, layers: int, fast: dict) -> dict:
    """The compiled path's row beside the torch one's ``fast`` (the same image, checked), or a row saying why it
    did not run."""
    if not native.available():
        return {"width": w, "height": h, "layers": layers, "outside": 0, "gaussians": fast["gaussians"],
                "tile": NATIVE_TILE, "path": f"compiled (not built: {native.why_not()})"}
    row = time_step(w, h, reps, layers=layers, compiled=True)
    _same_image(fast, row, f"the compiled and torch paths disagree at {w}x{h}, {layers} layers")
    row["speedup_vs_fast"] = fast["total_s"] / row["total_s"]
    return row


def run_raster_bench(resolutions=RESOLUTIONS, tiles=(4,), layers=LAYERS, reps: int = 3,
                     plain_max_gaussians: int = PLAIN_MAX_GAUSSIANS, outside=(0,)) -> dict:
    rows = []
    for (w, h) in resolutions:
        for n in layers:
            for t in tiles:
                for f in (f for f in outside if f > 0):
                    whole = time_step(w, h, reps, t, n, outside=f, cull=False)
                    culled = time_step(w, h, reps, t, n, outside=f)
                    _same_image(whole, culled, f"the view cull changes the image at {w}x{h}, {n} layers, {f} outside")
                    culled["speedup_vs_no_cull"] = whole["total_s"] / culled["total_s"]
                    rows += [whole, culled]
                if 0 not in outside:
                    continue
                fast = time_step(w, h, reps, t, n, fast=True, compiled=False)
                compiled = _compiled_row(w, h, reps, n, fast)
                if fast["gaussians"] > plain_max_gaussians:
                    rows += [{"width": w, "height": h, "layers": n, "outside": 0, "gaussians": fast["gaussians"],
                              "tile": t, "path": "plain (not run: memory)"}, fast, compiled]
                    continue
                plain = time_step(w, h, reps, t, n, fast=False)
                _same_image(plain, fast, f"fast and plain paths disagree at {w}x{h}, {n} layers, tile {t}")
                for r in (fast, compiled):
                    if "total_s" in r:
                        r["speedup_vs_plain"] = plain["total_s"] / r["total_s"]
                rows += [plain, fast, compiled]
    base = next((r for r in rows if (r["width"], r["height"], r["layers"], r["outside"], r["path"])
                 == (320, 240, 1, 0, "fast") and r["tile"] == 4), rows[0])
    for r in rows:
        if "total_s" in r:
            r["vs_320x240_1_layer_fast"] = r["total_s"] / base["total_s"]
    return {"rows": rows, "torch": torch.__version__, "threads": torch.get_num_threads(), "machine": platform.processor(),
            "notes": [f"forward + backward of an L1 loss, best of {reps}; the paths in this one run draw the same "
                      "image (the loss is checked); target for 320x240, 1 layer: <= 1.0 s",
                      "compiled: the fast path in C++ (render/native_*.cpp: projection, binning and "
                      f"compositing in {NATIVE_TILE} px tiles), what renders wherever it is built; fast: the "
                      "same path in torch",
                      f"the plain path is not run above {plain_max_gaussians:,} Gaussians (its autograd "
                      "intermediates outgrow memory)",
                      "outside F: the scene plus F copies of it beside the view; the fast path with and without "
                      "its view cull (the same image: the loss is checked)"]}


COLUMNS = ["width", "height", "layers", "outside", "gaussians", "tile", "path", "forward_s", "backward_s", "total_s",
           "speedup_vs_plain", "speedup_vs_fast", "speedup_vs_no_cull", "vs_320x240_1_layer_fast"]
