"""Keypoint refinement (``localize.refine``) and the map's landmarks (``model.landmarks``): real poselib,
real map files, and the tiny scene's map localized with and without it."""
import numpy as np
import pytest
import torch

from export.conventions import project_points, rigid_from_Rt
from mace_engine.errors import MaceError
from mace_engine.localize.metrics import pose_errors
from mace_engine.localize.refine import RefineConfig, guided_matches, refine_pose
from mace_engine.model.head import ExpertHead, HeadConfig
from mace_engine.model.landmarks import Landmarks
from mace_engine.model.mapfile import SceneMap, content_digest, load_map, save_map
from mace_engine.train.triangulate import FramePoints

K_33 = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
W, H = 320, 240


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _scene(n: int = 400, seed: int = 0):
    """A camera at the origin looking down +z (camera-to-world = identity), landmarks 5-30 m in front of it
    seen by one mapping frame at the same place, random unit descriptors."""
    rng = np.random.default_rng(seed)
    px_N2 = rng.uniform([10, 10], [W - 10, H - 10], (n, 2))
    z_N = rng.uniform(5, 30, n)
    pts_N3 = np.concatenate([(px_N2 - K_33[:2, 2]) / K_33[0, 0] * z_N[:, None], z_N[:, None]], axis=1)
    desc_NC = rng.normal(size=(n, 64))
    desc_NC /= np.linalg.norm(desc_NC, axis=1, keepdims=True)
    c2w = np.eye(4)
    fp = FramePoints(px_N2, pts_N3, desc_NC.astype(np.float16))
    return c2w, px_N2, pts_N3, desc_NC, Landmarks.from_frames([fp], c2w[None])


def test_refinement_recovers_the_pose_from_a_prior_20cm_and_1deg_off():
    true_c2w, px_N2, _, desc_NC, lm = _scene()
    prior = rigid_from_Rt(_rot_z(1.0), np.array([0.2, -0.1, 0.15]))
    prior_err = pose_errors(true_c2w, prior)
    assert prior_err[0] > 0.2 and prior_err[1] > 0.9
    r = refine_pose(px_N2 + np.random.default_rng(1).normal(0, 0.3, px_N2.shape), desc_NC, K_33, W, H, prior, lm)
    assert r.c2w_44 is not None and r.inliers > 300
    t_err, r_err = pose_errors(true_c2w, r.c2w_44)
    assert t_err < 0.03 and r_err < 0.1


def test_refinement_does_not_hold_without_matching_descriptors():
    true_c2w, px_N2, _, desc_NC, lm = _scene()
    other = np.random.default_rng(5).normal(size=desc_NC.shape)
    other /= np.linalg.norm(other, axis=1, keepdims=True)
    r = refine_pose(px_N2, other, K_33, W, H, true_c2w, lm)
    assert r.c2w_44 is None and r.matches < 20


def test_guided_matches_only_near_the_prior_projection():
    true_c2w, px_N2, pts_N3, desc_NC, _ = _scene(50)
    qi, li = guided_matches(px_N2, desc_NC, K_33, true_c2w, pts_N3, desc_NC, 24.0, 0.8)
    assert len(qi) == 50 and (qi == li).all()
    # A prior 2 m sideways (13-80 px of parallax at 5-30 m): only the landmarks it still projects within
    # 24 px of their keypoint are candidates.
    far = rigid_from_Rt(np.eye(3), np.array([2.0, 0, 0]))
    proj, _ = project_points(K_33, far, pts_N3)
    near = np.linalg.norm(proj - px_N2, axis=1) <= 24
    qi, li = guided_matches(px_N2, desc_NC, K_33, far, pts_N3, desc_NC, 24.0, 0.8)
    assert set(qi.tolist()) == set(np.nonzero(near)[0].tolist())


def test_landmarks_pick_near_frames_facing_the_same_way():
    c2ws = np.stack([rigid_from_Rt(np.eye(3), np.array([x, 0, 0])) for x in (0.0, 1.0, 5.0)]
                    + [rigid_from_Rt(np.diag([-1.0, 1, -1]), np.array([0.5, 0, 0]))])  # the last looks back
    fps = [FramePoints(np.zeros((2, 2)), np.full((2, 3), float(i)), np.ones((2, 64), np.float16) / 8) for i in range(4)]
    lm = Landmarks.from_frames(fps, c2ws)
    assert lm.near_frames(c2ws[0], 2, 60.0).tolist() == [0, 1]
    assert lm.near_frames(c2ws[3], 4, 60.0).tolist() == [3]
    assert lm.of_frames(np.array([1])).tolist() == [2, 3]
    assert np.allclose(lm.descriptors(np.array([0])), 1 / np.sqrt(64), atol=1e-3)


def test_landmarks_travel_in_the_map_file(tmp_path):
    *_, lm = _scene(30)
    head = ExpertHead(HeadConfig(64, 32, 1, 1), torch.zeros(1, 3))
    m = SceneMap(encoder={"spec": "xfeat", "channels": 64, "weights_sha256": "0" * 64}, short_side=240,
                 experts=[head], landmarks=lm)
    save_map(m, tmp_path / "m.mace")
    back = load_map(tmp_path / "m.mace").landmarks
    assert len(back) == 30 and back.descriptors_LC.dtype == np.int8
    assert np.array_equal(back.points_L3, lm.points_L3) and np.array_equal(back.descriptors_LC, lm.descriptors_LC)
    # A map whose landmark arrays do not fit together is a clear error, not a crash later.
    d = torch.load(tmp_path / "m.mace", weights_only=True)
    d["landmarks"]["frame_L"] = d["landmarks"]["frame_L"] + 7
    d["digest"] = content_digest(d)  # written so (by another tool, say), not damaged on the way
    torch.save(d, tmp_path / "bad.mace")
    with pytest.raises(MaceError, match="bad.mace: landmarks are malformed"):
        load_map(tmp_path / "bad.mace")


def test_rematch_pass_drops_the_decoys_the_wide_window_let_in():
    """Half the landmarks have a decoy: the same descriptor, 12-20 px away in the view (a repeated
    texture). From a prior 20 cm / 1 deg off, the 24 px window lets the decoys win those keypoints (they
    come first, so they win the tie); the pose still holds on the other half. One rematch pass from that
    pose, within 8 px, leaves the decoys out and keeps nearly every keypoint."""
    true_c2w, px_N2, pts_N3, desc_NC, _ = _scene()
    rng = np.random.default_rng(3)
    half = np.arange(0, len(px_N2), 2)
    ang = rng.uniform(0, 2 * np.pi, len(half))
    off_D2 = rng.uniform(12, 20, len(half))[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    z_D = pts_N3[half, 2]
    decoy_px = px_N2[half] + off_D2
    decoy_D3 = np.concatenate([(decoy_px - K_33[:2, 2]) / K_33[0, 0] * z_D[:, None], z_D[:, None]], axis=1)
    fp = FramePoints(np.concatenate([decoy_px, px_N2]), np.concatenate([decoy_D3, pts_N3]),
                     np.concatenate([desc_NC[half], desc_NC]).astype(np.float16))
    lm = Landmarks.from_frames([fp], true_c2w[None])
    prior = rigid_from_Rt(_rot_z(1.0), np.array([0.2, -0.1, 0.15]))
    kp_N2 = px_N2 + np.random.default_rng(1).normal(0, 0.3, px_N2.shape)
    once = refine_pose(kp_N2, desc_NC, K_33, W, H, prior, lm, RefineConfig(rematch_passes=0))
    twice = refine_pose(kp_N2, desc_NC, K_33, W, H, prior, lm, RefineConfig(rematch_passes=1, rematch_px=8.0))
    assert once.c2w_44 is not None and once.inliers < 0.75 * len(px_N2)
    assert twice.c2w_44 is not None and twice.inliers > 0.9 * len(px_N2) > once.inliers
    assert pose_errors(true_c2w, twice.c2w_44)[0] < 0.03
