"""``mace bench splat MAP DATA``: the feed-forward head vs per-scene 3DGS optimisation (same rasterizer,
same points, same wall-clock budget), scored on the same input and held-out views; PSNR-vs-time curve."""
from __future__ import annotations

import platform
from pathlib import Path

import numpy as np
import torch

from mace_engine.data import load_capture
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.model.mapfile import load_map
from mace_engine.splat.baseline import init_from_views, optimise_scene
from mace_engine.splat.head import GaussianHead, GaussianHeadConfig
from mace_engine.splat.merge import concat_gaussians, voxel_size_m
from mace_engine.splat.metrics import psnr, ssim
from mace_engine.splat.pipeline import evenly, nearest_views
from mace_engine.splat.train import SplatConfig, render_view, train_gaussian_head, view_gaussians
from mace_engine.splat.views import SplatView, make_view

COLUMNS = ["method", "budget_min", "steps", "n_gaussians", "input_psnr", "input_ssim", "heldout_psnr", "heldout_ssim"]


def _mean(xs: list, i: int) -> float | None:
    return float(np.mean([x[i] for x in xs])) if xs else None


@torch.no_grad()
def _scores(render_for, views, tests):
    inp = [(psnr(o, t), ssim(o, t)) for o, t in (render_for(v, v) for v in views)]
    held = [(psnr(o, t), ssim(o, t)) for o, t in (render_for(None, v) for v in tests)]
    return {"input_psnr": _mean(inp, 0), "input_ssim": _mean(inp, 1), "heldout_psnr": _mean(held, 0),
            "heldout_ssim": _mean(held, 1)}


def run_splat_bench(map_path: Path, data: Path, minutes: float, max_views: int = 64, eval_views: int = 8,
                    figure: Path | None = None) -> dict:
    m = load_map(map_path)
    loc = Localizer(m, encoder_from_info(m.encoder))
    capture = load_capture(data)
    views = [make_view(loc, f) for f in evenly(capture.split("train"), max_views)]
    tests = [make_view(loc, f) for f in evenly(capture.split("test"), eval_views)]
    test_frames = evenly(capture.split("test"), eval_views)
    eval_set = evenly(views, eval_views)
    cfg = SplatConfig(minutes=minutes)
    head = GaussianHead(GaussianHeadConfig(in_channels=views[0].feats_Chw.shape[0]))
    head_hist = train_gaussian_head(head, views, cfg)

    def head_render(src, target):
        if src is not None:
            return render_view(view_gaussians(head, src), src).image_HW3, src.image_3HW.permute(1, 2, 0)
        f = test_frames[tests.index(target)]
        g = concat_gaussians([view_gaussians(head, views[j]) for j in nearest_views(f, views, 2)])
        return render_view(g, target).image_HW3, target.image_3HW.permute(1, 2, 0)

    rows = [{"method": "feed-forward head", "budget_min": minutes, "steps": len(head_hist),
             "n_gaussians": int(views[0].size[0] * views[0].size[1]), **_scores(head_render, eval_set, tests)}]
    base_row, base_hist = run_baseline(views, eval_set, tests, cfg)
    rows.append(base_row)
    if figure is not None:
        plot_curves({"feed-forward head": head_hist, "per-scene 3DGS": base_hist}, figure)
    return {"benchmark": "splat", "map": str(map_path), "data": str(data), "machine": platform.processor(),
            "threads": torch.get_num_threads(), "rows": rows,
            "curves": {"head": [(h["t_s"], h["psnr"]) for h in head_hist],
                       "baseline": [(h["t_s"], h["psnr"]) for h in base_hist]},
            "notes": ["input views: mapping views rendered from their own Gaussians (head) or the scene (baseline); "
                      "held-out: test frames at their ground-truth poses, from the 2 nearest mapping views' Gaussians "
                      "(head) or the scene (baseline)", "LPIPS: unavailable (no backbone weights here)"]}


def run_baseline(views: list[SplatView], eval_set: list[SplatView], tests: list[SplatView],
                 cfg: SplatConfig) -> tuple[dict, list[dict]]:
    """Per-scene 3DGS from the same localizer points for ``cfg.minutes``: its table row (scored on the input
    views ``eval_set`` and the held-out ``tests`` at their own poses) and its PSNR history."""
    init = init_from_views(views, voxel_m=voxel_size_m(views, voxel_px=2.0))
    scene, history = optimise_scene(init, views, cfg)

    def render(src, target):
        v = src or target
        return render_view(scene, v).image_HW3, v.image_3HW.permute(1, 2, 0)

    return ({"method": "per-scene 3DGS (same points)", "budget_min": cfg.minutes, "steps": len(history),
             "n_gaussians": int(scene.means_N3.shape[0]), **_scores(render, eval_set, tests)}, history)


def plot_curves(curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mace_engine.atomic import atomic_file

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, hist in curves.items():
        t = np.array([h["t_s"] for h in hist]) / 60
        p = np.array([h["psnr"] for h in hist])
        k = max(1, len(p) // 50)
        smooth = np.convolve(p, np.ones(k) / k, mode="valid")
        ax.plot(t[k - 1:], smooth, label=name)
    ax.set_xlabel("training time (min, 2 CPU cores)")
    ax.set_ylabel("training-view PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
