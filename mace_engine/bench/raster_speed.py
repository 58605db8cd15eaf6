"""``mace bench raster``: forward + backward time of the CPU rasterizer with one Gaussian per pixel (the
splat head's output density), at several resolutions, float32, in one run.

The scene: every pixel back-projected onto a slanted wall 4..8 m away, each Gaussian about a pixel and a
half wide (the head's footprint), opacity 0.7, random colours; the loss is an L1 to a random image."""
from __future__ import annotations

import platform
import time

import torch

from mace_engine.render import Gaussians, render

RESOLUTIONS = ((160, 120), (320, 240), (640, 480))


def wall_scene(width: int, height: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij")
    z = 4.0 + 4.0 * u / width  # slanted wall
    x, y = (u - K[0, 2]) / f * z, (v - K[1, 2]) / f * z
    means = torch.stack([x, y, z], -1).reshape(-1, 3)
    n = means.shape[0]
    scales = (0.75 * z.reshape(-1, 1) / f).repeat(1, 3) * (0.8 + 0.4 * torch.rand(n, 3, generator=g))
    quats = torch.randn(n, 4, generator=g)
    sh = torch.randn(n, 1, 3, generator=g) * 0.5
    return Gaussians(means, quats, scales, torch.full((n,), 0.7), sh), K, torch.rand(height, width, 3, generator=g)


def time_step(width: int, height: int, reps: int = 3, tile: int = 16) -> dict:
    g, K, target = wall_scene(width, height)
    params = [g.means_N3, g.quats_N4, g.scales_N3, g.opacities_N, g.sh_NK3]
    for p in params:
        p.requires_grad_(True)
    c2w = torch.eye(4)

    def step():
        t0 = time.perf_counter()
        out = render(g, c2w, K, width, height, tile=tile)
        loss = (out.image_HW3 - target).abs().mean()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        for p in params:
            p.grad = None
        return t1 - t0, t2 - t1

    step()  # warm-up
    fw, bw = zip(*[step() for _ in range(reps)])
    return {"width": width, "height": height, "gaussians": width * height, "tile": tile,
            "forward_s": min(fw), "backward_s": min(bw), "total_s": min(a + b for a, b in zip(fw, bw))}


def run_raster_bench(resolutions=RESOLUTIONS, tiles=(4, 8, 16), reps: int = 3) -> dict:
    rows = [time_step(w, h, reps, t) for (w, h) in resolutions for t in tiles]
    base = next((r for r in rows if (r["width"], r["height"]) == (320, 240) and r["tile"] == 4), rows[0])
    for r in rows:
        r["vs_320x240_t4"] = r["total_s"] / base["total_s"]
    return {"rows": rows, "torch": torch.__version__, "threads": torch.get_num_threads(), "machine": platform.processor(),
            "notes": ["one Gaussian per pixel; forward + backward of an L1 loss, best of "
                      f"{reps}; target for 320x240: <= 1.0 s"]}


COLUMNS = ["width", "height", "gaussians", "tile", "forward_s", "backward_s", "total_s", "vs_320x240_t4"]
