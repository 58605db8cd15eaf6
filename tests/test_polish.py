"""Polishing merged.ply (mace_engine/splat/polish.py) on exact geometry: a textured wall seen by three
cameras, its photos rendered from the true Gaussians, the merged set starting with the wrong colours."""
from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch

from export.sh import C0
from mace_engine.render import Gaussians
from mace_engine.splat.metrics import psnr
from mace_engine.splat.polish import PolishConfig, check_polish, polish_merged
from mace_engine.splat.train import render_view
from mace_engine.splat.views import SplatView

W, H, F, WALL_Z = 64, 48, 60.0, 10.0
K_33 = torch.tensor([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def wall(colour: bool) -> Gaussians:
    """A wall at z = 10 m (world = OpenCV camera axes), one Gaussian every 0.2 m over 16 x 12 m; ``colour``:
    stripes that vary along x and y (the truth, within 0.15 of grey: a few dozen of the optimiser's colour
    steps), else all grey."""
    y, x = torch.meshgrid(torch.arange(-6, 6, 0.2), torch.arange(-8, 8, 0.2), indexing="ij")
    means_N3 = torch.stack([x, y, torch.full_like(x, WALL_Z)], -1).reshape(-1, 3)
    n = len(means_N3)
    rgb_N3 = torch.stack([0.5 + 0.15 * torch.sin(2.0 * means_N3[:, 0]), 0.5 + 0.15 * torch.cos(1.5 * means_N3[:, 1]),
                          torch.full((n,), 0.4)], -1) if colour else torch.full((n, 3), 0.5)
    return Gaussians(means_N3, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.full((n, 3), 0.15),
                     torch.full((n,), 0.9), ((rgb_N3 - 0.5) / C0)[:, None])


def view_at(x: float, truth: Gaussians) -> SplatView:
    """A camera at (x, 0, 0) looking down +z; its photo is the truth rendered there."""
    c2w_44 = torch.eye(4)
    c2w_44[0, 3] = x
    empty = SplatView(f"x{x}", torch.zeros(3, H, W), torch.zeros(1, 1, 1), torch.zeros(1, 1, 1),
                      torch.full((H, W), WALL_Z), K_33, c2w_44, 0)
    with torch.no_grad():
        photo_3HW = render_view(truth, empty).image_HW3.permute(2, 0, 1).contiguous()
    return SplatView(empty.name, photo_3HW, empty.feats_Chw, empty.logdepth_1hw, empty.depth_HW, K_33, c2w_44, 0)


def scores(g: Gaussians, views: list[SplatView]) -> list[float]:
    with torch.no_grad():
        return [psnr(render_view(g, v).image_HW3, v.image_3HW.permute(1, 2, 0)) for v in views]


def test_polishing_fits_the_merged_set_to_every_view():
    torch.manual_seed(0)
    views = [view_at(x, wall(colour=True)) for x in (-1.0, 0.0, 1.0)]
    grey = wall(colour=False)
    before = scores(grey, views)
    out, history = polish_merged(grey, views, PolishConfig(minutes=10, max_steps=80))
    after = scores(out, views)
    assert len(history) == 80 and {h["step"] for h in history} == set(range(1, 81))
    assert all(a > b + 3 for a, b in zip(after, before)), (before, after)  # every view, not only one
    assert (out.opacities_N >= PolishConfig().min_opacity).all() and len(out.opacities_N) <= len(grey.opacities_N)
    assert torch.allclose(out.quats_N4.norm(dim=-1), torch.ones(len(out.quats_N4)))  # as a splat file wants them
    assert torch.equal(grey.sh_NK3, wall(colour=False).sh_NK3)  # the input is not changed in place


def test_what_no_view_sees_is_left_as_it_was():
    """The wall's ends, outside all three views (each sees 10.6 m of the 16 m wall at 10 m), get no gradient, so
    they come back as they went in, and each step draws a part of the set (the history says how much)."""
    views = [view_at(x, wall(colour=True)) for x in (-1.0, 0.0, 1.0)]
    grey = wall(colour=False)
    out, history = polish_merged(grey, views, PolishConfig(minutes=10, max_steps=12, min_opacity=0.0))
    outside_N = grey.means_N3[:, 0].abs() > 7.2  # beyond 6.3 m plus a splat's 3-sigma reach
    assert int(outside_N.sum()) > 100 and all(0 < h["n_drawn"] <= (~outside_N).sum() for h in history)
    for before, after in zip((grey.means_N3, grey.scales_N3, grey.opacities_N, grey.sh_NK3),
                             (out.means_N3, out.scales_N3, out.opacities_N, out.sh_NK3)):
        torch.testing.assert_close(after[outside_N], before[outside_N], rtol=0, atol=1e-6)
        assert (after[~outside_N] - before[~outside_N]).abs().amax() > 1e-3


def test_a_budget_too_short_for_every_view_says_so(caplog):
    """Minutes that end before each view had a step (a big merged set on a slow machine) are nearly wasted:
    the polish says so, and not when its step limit, not the clock, stopped it."""
    views = [view_at(x, wall(colour=True)) for x in (-1.0, 0.0, 1.0)]
    grey = wall(colour=False)
    with caplog.at_level("WARNING", logger="mace_engine.splat.polish"):
        _, history = polish_merged(grey, views, PolishConfig(minutes=1e-9, max_steps=100))
    assert len(history) < 3 and "fewer than the 3 views" in caplog.text and "--polish-minutes" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="mace_engine.splat.polish"):
        _, history = polish_merged(grey, views, PolishConfig(minutes=10, max_steps=2))
    assert len(history) == 2 and caplog.text == ""


def test_no_budget_writes_the_merged_set_as_it_is():
    views = [view_at(0.0, wall(colour=True))]
    grey = wall(colour=False)
    for cfg in (PolishConfig(minutes=0), PolishConfig(max_steps=0)):
        out, history = polish_merged(grey, views, cfg)
        assert out is grey and history == []


@pytest.mark.parametrize("minutes", [-1.0, math.nan, math.inf])
def test_a_bad_budget_is_refused(minutes):
    with pytest.raises(ValueError, match="0 or more minutes"):
        check_polish(PolishConfig(minutes=minutes))


def test_mace_splat_refuses_a_bad_polish_budget_before_reading_anything(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mace_engine", "splat", str(tmp_path / "no.mace"),
                        str(tmp_path / "no-data"), "-o", str(tmp_path / "out"), "--polish-minutes", "-2"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "--polish-minutes" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()
