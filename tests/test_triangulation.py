"""Triangulated depth targets: the two-view geometry, the buffer's cell assignment, the loss term, and the
whole path on the tiny scene's real renders against their rendered depth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from export.conventions import invert_rigid, project_points
from mace_engine.train.buffer import cell_targets
from mace_engine.train.loss import LossConfig, reprojection_loss
from mace_engine.train.triangulate import (TriangulationConfig, detect, fundamental, mutual_matches, neighbour_pairs,
                                           pair_depths, sampson_px, spread_to_cells, triangulate_frames,
                                           triangulate_pair, FramePoints)

K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])


def _c2w(centre, yaw_deg=0.0):
    """Camera-to-world (OpenCV axes) at ``centre``, looking along +z of the world turned by ``yaw_deg``."""
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre
    return T


def _scene_points(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(8, 30, n)], axis=1)


def test_spread_gives_nearby_cells_the_nearest_keypoints_depth_on_their_own_ray():
    c2w = _c2w([1.0, -0.5, 2.0], yaw_deg=20)
    px_M2 = np.array([[40.0, 40.0], [200.0, 120.0]])  # on cells (5, 5) and (25, 15) of the 8-px grid
    z_M = np.array([6.0, 25.0])
    from export.conventions import backproject_depth
    pts = FramePoints(px_M2, backproject_depth(K, c2w, px_M2, z_M))
    assert spread_to_cells(pts, K, c2w, 240, 320, 0.0) is pts
    out = spread_to_cells(pts, K, c2w, 240, 320, 8.0)
    np.testing.assert_array_equal(out.pixels_M2[:2], px_M2)  # the keypoints stay, first
    new_px, new_X = out.pixels_M2[2:], out.points_M3[2:]
    # Within 8 px of a keypoint on the grid: its 4 edge neighbours (the diagonal ones are 11.3 px away).
    assert len(new_px) == 8
    assert not any((new_px == p).all(axis=1).any() for p in px_M2)  # a keypoint's own cell is not doubled
    d_N2 = np.linalg.norm(new_px[:, None] - px_M2[None], axis=2)
    assert (d_N2.min(axis=1) == 8.0).all()
    proj_N2, z_N = project_points(K, c2w, new_X)
    np.testing.assert_allclose(proj_N2, new_px, atol=1e-6)  # on the cell's own ray
    np.testing.assert_allclose(z_N, z_M[d_N2.argmin(axis=1)], atol=1e-9)  # at the nearest keypoint's depth
    assert len(spread_to_cells(pts, K, c2w, 240, 320, 12.0).pixels_M2) == 2 + 16  # diagonals join at 12 px


def test_pair_triangulation_recovers_the_points_and_epipolar_distance_flags_wrong_matches():
    a, b = _c2w([0, 0, 0]), _c2w([1.5, 0.2, 0.3], yaw_deg=5)
    X = _scene_points()
    xa, za = project_points(K, a, X)
    xb, zb = project_points(K, b, X)
    Xt, angle, err, z, z_b = triangulate_pair(K, a, xa, K, b, xb)
    np.testing.assert_allclose(Xt, X, atol=1e-6)
    np.testing.assert_allclose(z, za, rtol=1e-9)
    np.testing.assert_allclose(z_b, zb, rtol=1e-9)
    assert err.max() < 1e-6 and (angle > 2).all()
    F = fundamental(K, invert_rigid(a), K, invert_rigid(b))
    assert sampson_px(F, xa, xb).max() < 1e-6
    # A match moved 5 px along the vertical, off the (mostly horizontal) epipolar lines, is flagged.
    assert np.median(sampson_px(F, xa, xb + [0, 5])) > 2


def test_mutual_matches_keep_only_mutual_similar_pairs():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(6, 64))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    perm = np.array([3, 0, 5, 1, 4, 2])
    m = mutual_matches(d, d[perm], 0.8)
    assert sorted(map(tuple, m.tolist())) == sorted((int(perm[j]), j) for j in range(6))
    assert len(mutual_matches(d, -d, 0.8)) == 0  # dissimilar: no match passes the cosine
    assert mutual_matches(d, d[:0], 0.8).shape == (0, 2)


def test_neighbours_exclude_the_frame_itself_and_cameras_facing_away():
    c2w = np.stack([_c2w([0, 0, 0]), _c2w([1, 0, 0]), _c2w([0.5, 0, 0], yaw_deg=180), _c2w([5, 0, 0])])
    pairs = neighbour_pairs(c2w, TriangulationConfig(neighbours=8, max_view_angle_deg=60))
    assert pairs[0] == [1, 3] and pairs[2] == []
    # far_neighbours adds ranks round(2 x geomspace(1.5, 4, 2)) = 3 and 8 of the nearest-first order.
    line = np.stack([_c2w([x, 0, 0]) for x in range(12)])
    pairs = neighbour_pairs(line, TriangulationConfig(neighbours=2, far_neighbours=2))
    assert pairs[0] == [1, 2, 4, 9] and sorted(pairs[11]) == [2, 7, 9, 10]


def test_cell_targets_give_each_point_its_nearest_cell_and_nan_elsewhere():
    w2c = np.eye(4)
    # Two points project into cell (row 1, col 2) (centre pixel (16, 8)), the nearer to the centre wins.
    pts = np.array([[16 - 160, 8 - 120, 200.0], [19 - 160, 8 - 120, 200.0], [40 - 160, 24 - 120, 200.0]]) / 200.0 * 10
    t_N3 = cell_targets(pts, K, w2c, h=5, w=8, offset_px=0.0).numpy().reshape(5, 8, 3)
    np.testing.assert_allclose(t_N3[1, 2], pts[0], rtol=1e-6)
    np.testing.assert_allclose(t_N3[3, 5], pts[2], rtol=1e-6)
    assert np.isnan(t_N3).any(axis=2).sum() == 5 * 8 - 2
    behind = cell_targets(-pts, K, w2c, 5, 8, 0.0)
    assert torch.isnan(behind).all()


def test_triangulation_term_penalises_wrong_depth_along_the_ray_and_ignores_cells_without_target():
    w2c_N34 = torch.eye(4)[:3][None].repeat(3, 1, 1)
    K_N33 = torch.from_numpy(K).float()[None].repeat(3, 1, 1)
    pixel_N2 = torch.tensor([[160.0, 120.0], [210.0, 95.0], [110.0, 145.0]])  # rays exact in float
    rays_N3 = torch.cat([(pixel_N2 - torch.tensor([160.0, 120.0])) / 200.0, torch.ones(3, 1)], dim=1)
    target_N3 = rays_N3 * 12.0
    target_N3[2] = float("nan")
    cfg0, cfg = LossConfig(depth_prior=0.0, triangulation=0.0), LossConfig(depth_prior=0.0, triangulation=40.0)
    right = (rays_N3 * 12.0).requires_grad_()
    wrong = (rays_N3 * 18.0).requires_grad_()  # the same pixels: no reprojection error, 50 % too deep
    l_right, _ = reprojection_loss(right, pixel_N2, w2c_N34, K_N33, 5.0, cfg, target_N3)
    l_wrong, _ = reprojection_loss(wrong, pixel_N2, w2c_N34, K_N33, 5.0, cfg, target_N3)
    l0, _ = reprojection_loss(wrong, pixel_N2, w2c_N34, K_N33, 5.0, cfg0, target_N3)
    assert l_right.item() == pytest.approx(0.0, abs=1e-4) and l0.item() == pytest.approx(0.0, abs=1e-4)
    assert l_wrong.item() == pytest.approx(2 * 40.0 * 0.5 / 3, rel=1e-4)  # two cells with targets, mean over 3
    l_wrong.backward()
    assert torch.isfinite(wrong.grad).all() and wrong.grad[2].abs().sum() == 0 and wrong.grad[0, 2] > 0


def test_tiny_scene_triangulated_depths_agree_with_the_rendered_depth(tiny_scene: Path):
    from mace_engine.data import load_capture
    from mace_engine.data.images import load_frame_image

    frames = load_capture(tiny_scene).split("train")
    loaded = [load_frame_image(f, None) for f in frames]
    # triangulate_frames matches a pair once for both frames: that needs pair_depths symmetric in them.
    kps = detect([im for im, _ in loaded[:2]], TriangulationConfig())
    Ks, c2ws = [k for _, k in loaded[:2]], np.stack([f.c2w_44 for f in frames[:2]])
    ab, ba = pair_depths(0, 1, kps, Ks, c2ws, TriangulationConfig()), pair_depths(1, 0, kps, Ks, c2ws, TriangulationConfig())
    assert len(ab[0]) > 20
    order_ab, order_ba = np.lexsort((ab[1], ab[0])), np.lexsort((ba[0], ba[1]))  # by frame 0's, then 1's index
    np.testing.assert_array_equal(ab[0][order_ab], ba[1][order_ba])
    np.testing.assert_array_equal(ab[1][order_ab], ba[0][order_ba])
    np.testing.assert_allclose(ab[2][order_ab], ba[3][order_ba], rtol=1e-6)
    pts = triangulate_frames([im for im, _ in loaded], [k for _, k in loaded], np.stack([f.c2w_44 for f in frames]))
    ratios = []
    for f, (im, k), p in zip(frames, loaded, pts):
        if not len(p.points_M3):
            continue
        depth = np.load(tiny_scene / "train" / "depth" / (Path(f.name).stem + ".npy"))
        assert depth.shape == im.shape[:2]
        u, v = (np.clip(np.round(p.pixels_M2[:, i]).astype(int), 0, depth.shape[1 - i] - 1) for i in (0, 1))
        z_true = depth[v, u]
        _, z = project_points(k, f.c2w_44, p.points_M3)
        ratios.append(z[z_true > 0] / z_true[z_true > 0])
    r = np.concatenate(ratios)
    assert sum(len(p.points_M3) for p in pts) > 20 * len(frames)  # a depth target on many cells
    # Close and unbiased, as the rendered depth says (at 160x120: 3.9 % median error, median ratio 0.991;
    # a wrong pose convention or pixel scale is tens of percent off).
    assert np.median(np.abs(r - 1)) < 0.08
    assert abs(np.median(r) - 1) < 0.03
