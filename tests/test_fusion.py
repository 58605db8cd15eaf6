"""Fusing views' Gaussians (mace_engine/splat/fusion.py) on exact geometry: a wall seen by a far and a near
camera, an object in front of it, a copy of a view, and the photo merge that uses it."""
from __future__ import annotations

import numpy as np
import torch

from mace_engine.render import Gaussians
from mace_engine.splat.fusion import FusionConfig, fuse_views, seen_better_elsewhere
from mace_engine.splat.views import ViewDepth

W, H, F = 64, 48, 100.0
K_33 = torch.tensor([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def camera_at(z: float) -> torch.Tensor:
    """Camera-to-world of a camera at (0, 0, z) looking down +z (OpenCV axes = world axes)."""
    c2w = torch.eye(4)
    c2w[2, 3] = z
    return c2w


def wall_view(z: float, wall_z: float = 10.0) -> ViewDepth:
    return ViewDepth(camera_at(z), K_33, torch.full((H, W), wall_z - z))


def centres(v: ViewDepth) -> torch.Tensor:
    """Each pixel back-projected to its depth (world frame), row-major."""
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    rays = torch.stack([uu, vv, torch.ones_like(uu)], -1).reshape(-1, 3) @ torch.linalg.inv(v.K_33).T
    return rays * v.depth_HW.reshape(-1, 1) + v.c2w_44[:3, 3]


def gaussians(means_N3: torch.Tensor) -> Gaussians:
    n = len(means_N3)
    return Gaussians(means_N3, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.full((n, 3), 0.01),
                     torch.full((n,), 0.9), torch.zeros(n, 1, 3))


def test_the_near_view_keeps_the_wall_it_sees_and_the_far_view_the_rest():
    far, near = wall_view(0.0), wall_view(5.0)  # the wall 10 and 5 away: the near view's pixel is half as wide
    views = [far, near]
    far_pts = centres(far)
    drop = seen_better_elsewhere(far_pts, 0, views, FusionConfig())
    # the near view sees the middle half of the far view's picture (in x and y) and nothing beyond it
    uv = far_pts[:, :2] / 5.0 * F + torch.tensor([(W - 1) / 2, (H - 1) / 2])
    in_near = (uv.round() >= 0).all(1) & (uv[:, 0].round() < W) & (uv[:, 1].round() < H)
    assert torch.equal(drop, in_near) and 0.2 < float(drop.float().mean()) < 0.3
    assert not seen_better_elsewhere(centres(near), 1, views, FusionConfig()).any()  # nobody sees it finer
    # what fusion leaves: the near view whole, the far view outside it
    fused = fuse_views([gaussians(far_pts), gaussians(centres(near))], views)
    assert len(fused[0].means_N3) == int((~in_near).sum()) and len(fused[1].means_N3) == H * W


def test_a_point_off_the_other_views_surface_stays():
    far, near = wall_view(0.0), wall_view(5.0)
    # on the axis: 1 % behind the wall (within 5 %: the same surface), 1 m in front of it, 3 m in front of it
    pts = torch.tensor([[0.0, 0, 10.1], [0.0, 0, 9.0], [0.0, 0, 7.0]])
    drop = seen_better_elsewhere(pts, 0, [far, near], FusionConfig(tolerance=0.05))
    assert drop.tolist() == [True, False, False]
    assert seen_better_elsewhere(pts, 0, [far, near], FusionConfig(tolerance=0.7)).tolist() == [True, True, True]


def test_a_copy_of_a_view_keeps_one_copy_and_tolerance_zero_keeps_all():
    a = wall_view(0.0)
    views = [a, wall_view(0.0)]
    pts = centres(a)
    assert not seen_better_elsewhere(pts, 0, views, FusionConfig()).any()  # ties go to the earlier view
    assert seen_better_elsewhere(pts, 1, views, FusionConfig()).all()
    off = FusionConfig(tolerance=0.0)
    assert not seen_better_elsewhere(pts, 1, views, off).any()
    assert sum(len(g.means_N3) for g in fuse_views([gaussians(pts)] * 2, views, off)) == 2 * H * W


def test_only_the_nearest_views_are_asked():
    """``neighbours`` bounds the work: a finer view beyond the nearest ``neighbours`` is not consulted."""
    views = [wall_view(0.0), wall_view(-1.0), wall_view(-2.0), wall_view(5.0)]  # the finest view is the farthest
    pts = centres(views[0])
    assert seen_better_elsewhere(pts, 0, views, FusionConfig(neighbours=3)).any()
    assert not seen_better_elsewhere(pts, 0, views, FusionConfig(neighbours=2)).any()


def test_photo_files_fuse_then_merge_the_same_in_any_chunk(tmp_path):
    """``merge_photo_files`` with the photos' depths: each file loses what an earlier copy of its camera
    sees, whatever the chunk; the result is one fused merge of all the files."""
    from export.io import read_splats, write_splats
    from export.splats import SplatSet
    from mace_engine.splat.merge import from_splat_set, merge_views, select
    from mace_engine.splat.photos import merge_photo_files

    rng = np.random.default_rng(1)
    view = wall_view(0.0)
    files = []
    for i in range(4):
        n = 4000
        pts = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(9, 11, n)]  # around the wall, in the view
        q = rng.normal(size=(n, 4))
        files.append(tmp_path / f"{i}.ply")
        write_splats(files[-1], SplatSet(pts, q / np.linalg.norm(q, axis=1, keepdims=True),
                                         rng.uniform(0.01, 0.02, (n, 3)), rng.uniform(0.1, 1, n),
                                         rng.normal(size=(n, 1, 3)), {}))
    views = [view] * 4
    parts = [from_splat_set(read_splats(f)[0]) for f in files]
    fused = [select(g, ~seen_better_elsewhere(g.means_N3, j, views, FusionConfig())) for j, g in enumerate(parts)]
    # the first file keeps all; the others lose the half within 5 % of the wall's depth (z in 9.5-10.5)
    assert len(fused[0].means_N3) == 4000 and all(0.4 * 4000 < len(g.means_N3) < 0.6 * 4000 for g in fused[1:])
    once = merge_views(fused, 0.02)
    for chunk in (1, 5000, 10 ** 9):
        m = merge_photo_files(files, 0.02, {}, chunk=chunk, views=views, fusion=FusionConfig())
        assert np.array_equal(m.positions_N3, once.means_N3.numpy()), chunk
    unfused = merge_photo_files(files, 0.02, {})
    assert len(m.opacities_N) < len(unfused.opacities_N)
    # photos are fused only when asked: by default the photos' depths change nothing
    plain = merge_photo_files(files, 0.02, {}, views=views)
    assert np.array_equal(plain.positions_N3, unfused.positions_N3)
