"""Localization core parts: encoders (ACE file format), head files, augmentation, loss, PnP, metrics,
map files. Real torch, real poselib."""
import math

import numpy as np
import pytest
import torch

from export.conventions import invert_rigid, quat_wxyz_to_matrix
from mace_engine.encoders import cell_centers, make_encoder
from mace_engine.encoders.ace import AceEncoderNet, rgb_to_ace_input
from mace_engine.encoders.texture import cell_texture, textured_cells
from mace_engine.errors import MaceError
from mace_engine.localize.metrics import pose_errors, rotation_error_deg, summarize
from mace_engine.localize.pnp import PnPConfig, solve_pnp
from mace_engine.model.head import ExpertHead, HeadConfig, head_from_state_dict
from mace_engine.model.mapfile import SceneMap, content_digest, load_map, save_map
from mace_engine.train.augment import AugmentConfig, augment
from mace_engine.train.buffer import valid_cells
from mace_engine.train.loss import LossConfig, reprojection_loss, reprojection_loss_per_cell, soft_clamp_width

ACE_ENCODER_KEYS = [f"{n}.{p}" for n in ("conv1", "conv2", "conv3", "conv4", "res1_conv1", "res1_conv2", "res1_conv3",
                                         "res2_conv1", "res2_conv2", "res2_conv3", "res2_skip") for p in ("weight", "bias")]


def test_xfeat_encoder_stride_8_and_padding():
    enc = make_encoder("xfeat")
    assert enc.channels == 64 and len(enc.info.weights_sha256) == 64
    img = torch.rand(1, 3, 100, 140)  # not a multiple of 32: padded, never resized
    f = enc(img)
    assert f.shape == (1, 64, 13, 18)
    # An image already a multiple of 32 goes to the network untouched (padding only, never resizing).
    img32 = torch.rand(1, 3, 96, 128)
    assert torch.allclose(enc(img32), enc.net(img32)[0], atol=1e-6)


def test_ace_encoder_file_loads_with_acе_keys(tmp_path):
    torch.manual_seed(0)
    net = AceEncoderNet()
    state = net.state_dict()
    assert sorted(state) == sorted(ACE_ENCODER_KEYS)
    path = tmp_path / "ace_encoder_pretrained.pt"
    torch.save(state, path)  # a bare state_dict, as ACE ships it
    enc = make_encoder(f"ace:{path}")
    assert enc.channels == 512
    img = torch.rand(1, 3, 64, 80)
    want = net(rgb_to_ace_input(img))
    assert torch.allclose(enc(img), want, atol=1e-5) and want.shape == (1, 512, 8, 10)
    # grayscale normalisation: mean 0.4, std 0.25
    grey = torch.full((1, 3, 2, 2), 0.4)
    assert torch.allclose(rgb_to_ace_input(grey), torch.zeros(1, 1, 2, 2), atol=1e-6)


def test_ace_encoder_bad_files(tmp_path):
    with pytest.raises(MaceError, match="not found"):
        make_encoder(f"ace:{tmp_path / 'missing.pt'}")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(MaceError, match="bad.pt"):
        make_encoder(f"ace:{bad}")
    evil = tmp_path / "evil.pt"
    torch.save({"x": object.__new__(SceneMap)}, evil)  # not weights-only content
    with pytest.raises(MaceError, match="evil.pt"):
        make_encoder(f"ace:{evil}")


def test_ace_head_file_loads():
    """An ACE head state_dict (res3_conv1..3, 0c0.., fc1..3, mean + scale buffers) loads and equals ACE's maths."""
    torch.manual_seed(1)
    mean = torch.tensor([1.0, 2.0, 3.0])
    ours = ExpertHead(HeadConfig(512, 512, 1, 1), mean[None])
    ace_state = {k: v for k, v in ours.state_dict().items() if k != "centres"}
    ace_state["mean"] = mean.view(1, 3, 1, 1)
    ace_state["max_scale"], ace_state["min_scale"] = torch.tensor([4.0]), torch.tensor([0.01])
    head = head_from_state_dict(ace_state)
    assert head.cfg == HeadConfig(512, 512, 1, 1)
    x = torch.randn(3, 512)
    out = head.points(x)
    # ACE: sc[:3] / (softplus(sc[3], beta) + 1/max_scale) + mean, with identity skip (512 in)
    assert torch.allclose(out, ours.points(x), atol=1e-6)


def test_head_state_dict_describes_itself():
    h = ExpertHead(HeadConfig(64, 128, 2, 7), torch.randn(7, 3))
    h2 = head_from_state_dict(h.state_dict())
    assert h2.cfg == HeadConfig(64, 128, 2, 7)
    x = torch.randn(5, 64)
    assert torch.allclose(h.points(x), h2.points(x))


def test_an_expert_started_from_a_shared_head_predicts_what_it_did():
    """``start_from`` copies every layer and gives each of the new head's centres the logit of the other
    head's nearest centre: with the same centres the two heads agree exactly; with a region's subset (the
    nearest of the shared head's centres, 1 cm off) they agree on the points the shared head put near that
    subset, and the new head is a copy, not a view; a head with other layers (blocks, a skip conv) is refused
    rather than left partly random."""
    gen = torch.Generator().manual_seed(0)
    centres_N3 = torch.randn(20, 3, generator=gen) * 10
    shared = ExpertHead(HeadConfig(16, 32, 1, 20), centres_N3)
    x_MC = torch.randn(200, 16, generator=gen)
    same = ExpertHead(HeadConfig(16, 32, 1, 20), centres_N3.clone())
    same.start_from(shared)
    assert torch.equal(same.points(x_MC), shared.points(x_MC))
    with torch.no_grad():  # make the shared head put every point near centres 0-4
        shared.fc3.bias[4 + 5:] -= 30.0
    region = ExpertHead(HeadConfig(16, 32, 1, 5), centres_N3[:5] + 0.01)
    region.start_from(shared)
    assert (region.points(x_MC) - shared.points(x_MC)).norm(dim=1).max() < 0.05
    with torch.no_grad():
        region.res3_conv1.weight.zero_()
    assert shared.res3_conv1.weight.abs().sum() > 0
    with pytest.raises(ValueError, match="head_skip.weight is"):
        ExpertHead(HeadConfig(16, 64, 1, 5), centres_N3[:5]).start_from(shared)
    with pytest.raises(ValueError, match=r"2 residual blocks and width 32 here, 1 and 32 there\): only here 1c0.b"):
        ExpertHead(HeadConfig(16, 32, 2, 5), centres_N3[:5]).start_from(shared)
    with pytest.raises(ValueError, match=r"only here -; only there 0c0.bias"):
        ExpertHead(HeadConfig(16, 32, 0, 5), centres_N3[:5]).start_from(shared)
    narrow = ExpertHead(HeadConfig(32, 16, 1, 20), centres_N3)
    with pytest.raises(ValueError, match=r"only here -; only there head_skip.bias"):  # width = input: no skip conv
        ExpertHead(HeadConfig(32, 32, 1, 5), centres_N3[:5]).start_from(narrow)
    # Mismatched decoders, as the docstring says: one centre there -> this head's centres' mean; one centre
    # here -> the other head's offset around this head's one centre.
    ace = ExpertHead(HeadConfig(16, 32, 1, 1), centres_N3[:1])
    ace.start_from(shared)
    offset_M3 = ace.points(x_MC) - centres_N3[:1]
    many = ExpertHead(HeadConfig(16, 32, 1, 5), centres_N3[:5])
    many.start_from(ace)
    assert torch.allclose(many.points(x_MC), offset_M3 + centres_N3[:5].mean(0), atol=1e-4)
    offset_only = ExpertHead(HeadConfig(16, 32, 1, 20), torch.zeros(20, 3))  # every centre at 0: the offset
    offset_only.start_from(shared)
    assert torch.allclose(offset_M3, offset_only.points(x_MC), atol=1e-5)


def test_decoder_output_is_a_convex_combination_plus_offset():
    centres = torch.tensor([[0.0, 0, 0], [100.0, 0, 0]])
    h = ExpertHead(HeadConfig(8, 16, 0, 2), centres)
    with torch.no_grad():
        for p in h.parameters():
            p.zero_()
        h.fc3.bias[4] = 20.0  # logit of the first centre >> second
    out = h.points(torch.randn(4, 8))
    assert torch.allclose(out, torch.zeros(4, 3), atol=1e-3)


def test_augmentation_is_an_exact_camera_rotation():
    rng = np.random.default_rng(0)
    H, W = 120, 160
    K = np.array([[150.0, 0, 77.0], [0, 140.0, 61.0], [0, 0, 1]])
    w2c = np.eye(4)
    X = np.array([0.3, -0.2, 4.0])
    uv = (K @ X)[:2] / X[2]
    img = np.zeros((H, W, 3), np.uint8)
    img[int(round(uv[1])) - 1:int(round(uv[1])) + 2, int(round(uv[0])) - 1:int(round(uv[0])) + 2] = 255
    # ACE's in-plane rotation, then also yaw and pitch (the point stays inside the view at 8 degrees)
    for cfg in (AugmentConfig(brightness=0.0, contrast=0.0),
                AugmentConfig(brightness=0.0, contrast=0.0, max_tilt_deg=8.0)):
        tilts = []
        for _ in range(5):
            v = augment(img, K, w2c, cfg, rng)
            Xc = v.w2c_44[:3, :3] @ X + v.w2c_44[:3, 3]
            uv2 = (v.K_33 @ Xc)[:2] / Xc[2]
            ys, xs = np.nonzero(v.image_HW3[:, :, 0] > 60)
            assert math.hypot(xs.mean() - uv2[0], ys.mean() - uv2[1]) < 1.0
            assert v.mask_HW.shape == v.image_HW3.shape[:2]
            tilts.append(abs(v.w2c_44[2, :2]).max())  # the optical axis leaves the z axis only when tilted
        assert (max(tilts) > 0.02) == (cfg.max_tilt_deg > 0)


def test_valid_cells_need_the_whole_block_inside():
    mask = np.ones((20, 20), bool)
    mask[:, 13] = False
    keep = valid_cells(mask)
    assert keep.shape == (3, 3)
    # column 1 holds a masked pixel; column 2 and row 2 are partial blocks (16..19 of 16..23)
    assert keep[:2, 0].all() and not keep[:, 1].any() and not keep[:, 2].any() and not keep[2].any()


def test_cell_texture_is_the_spread_of_the_window_centred_on_the_cell():
    """A vertical edge at x = 16 (grey 0 | 200): with XFeat's offset 0 the cell at pixel 16 sees
    [12, 20), half of each side (std 100); with offset 4 the cell windows are the 8x8 blocks, which
    the edge does not cut. The grid is ceil(H / 8) x ceil(W / 8), like the encoders'."""
    im = np.zeros((20, 30, 3), np.uint8)
    im[:, 16:] = 200
    t = cell_texture(im, 0.0)
    assert t.shape == (3, 4)
    torch.testing.assert_close(t[:, 2], torch.full((3,), 100.0))
    assert t[:, [0, 1, 3]].max() == 0
    assert cell_texture(im, 4.0).max() == 0
    keep = textured_cells(im, 0.0, 2.0)
    assert keep.dtype == torch.bool and keep[:, 2].all() and not keep[:, [0, 1, 3]].any()
    assert textured_cells(im, 0.0, 0.0).all()  # 0: every cell, flat or not


def test_flat_cells_are_left_out_of_mapping_and_localization():
    """A map built with ``min_cell_std`` has no flat cells in its buffer, records the threshold, and its
    localizer gives PnP the same cells; a map from before the filter (no key) uses every cell."""
    from mace_engine.localize.localizer import Localizer
    from mace_engine.train.buffer import BufferConfig, build_buffer

    enc = make_encoder("xfeat")
    im = np.full((48, 64, 3), 90, np.uint8)
    im[:, 32:] = np.random.default_rng(0).integers(0, 255, (48, 32, 3))  # right half textured
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    still = AugmentConfig(scale_min=1.0, scale_max=1.0, max_rotation_deg=0.0, brightness=0.0, contrast=0.0)
    buf = build_buffer(enc, [None], BufferConfig(size=10_000, max_passes=2, augment=still, min_cell_std=4.0),
                       images=[(im, K, np.eye(4))])
    # XFeat's cell at pixel 8 j sees [8 j - 4, 8 j + 4): columns 4.. touch the textured half
    assert len(buf) > 0 and buf.pixel_N2[:, 0].min() >= 32
    head = ExpertHead(HeadConfig(64, 32, 0, 1), torch.zeros(1, 3))
    def localizer(config):
        return Localizer(SceneMap(encoder=enc.info.to_dict(), short_side=48, experts=[head], config=config), enc)
    keep_N, pix_M2 = localizer({"map": {"buffer": {"min_cell_std": 4.0}}}).cells(im, 6, 8)
    keep_hw = keep_N.reshape(6, 8)
    assert keep_hw[:, 4:].all() and not keep_hw[:, :4].any() and len(pix_M2) == keep_N.sum()
    assert localizer({}).cells(im, 6, 8)[0].all()
    # the cell order is the seed's alone: torch's global generator, advanced in between, changes nothing
    small = BufferConfig(size=20, max_passes=1, augment=still, min_cell_std=4.0)  # 20 of the view's 24 cells
    def pixels(seed):
        return build_buffer(enc, [None], small, seed=seed, images=[(im, K, np.eye(4))]).pixel_N2
    first = pixels(3)
    torch.rand(1000)
    assert torch.equal(pixels(3), first) and not torch.equal(pixels(4), first)


def test_cell_centres_opencv_convention():
    c = cell_centers(2, 3, 0.0)
    assert c[0, 0].tolist() == [0.0, 0.0] and c[1, 2].tolist() == [16.0, 8.0]
    assert cell_centers(1, 1, 4.0)[0, 0].tolist() == [4.0, 4.0]


def test_loss_schedule_and_proxy():
    cfg = LossConfig(depth_prior=0.0)  # ACE's terms (the prior: test_depth_prior_pulls_free_depth_toward_the_proxy)
    assert soft_clamp_width(0.0, cfg) == pytest.approx(50.0) and soft_clamp_width(1.0, cfg) == pytest.approx(1.0)
    assert soft_clamp_width(0.5, cfg) > 40  # the circular schedule stays wide for long
    K = torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])[None]
    w2c = torch.eye(4)[:3][None]
    px = torch.tensor([[50.0, 50.0]])
    # A point behind the camera: invalid, pulled toward (0, 0, 10) in the camera frame.
    pred = torch.tensor([[0.0, 0.0, -5.0]], requires_grad=True)
    loss, valid = reprojection_loss(pred, px, w2c, K, 10.0, cfg)
    assert not valid.any() and loss.item() == pytest.approx(15.0)
    loss.backward()
    assert pred.grad[0, 2] < 0  # gradient descent moves z up toward +10
    # A point on the ray: valid, zero loss.
    loss2, valid2 = reprojection_loss(torch.tensor([[0.0, 0.0, 3.0]]), px, w2c, K, 10.0, cfg)
    assert valid2.all() and loss2.item() == pytest.approx(0.0)
    # Per cell (the gate's targets): the two terms above, whose mean is the batch loss.
    both = torch.tensor([[0.0, 0.0, -5.0], [1.0, 0.0, 10.0]])
    per_cell = reprojection_loss_per_cell(both, px.repeat(2, 1), w2c.repeat(2, 1, 1), K.repeat(2, 1, 1), 10.0, cfg)
    assert per_cell[0].item() == pytest.approx(15.0) and per_cell[1].item() == pytest.approx(10.0 * math.tanh(1.0))
    mean, _ = reprojection_loss(both, px.repeat(2, 1), w2c.repeat(2, 1, 1), K.repeat(2, 1, 1), 10.0, cfg)
    assert per_cell.mean().item() == pytest.approx(mean.item())


def test_depth_prior_pulls_free_depth_toward_the_proxy():
    """A point exactly on its pixel's ray reprojects with zero error at any depth: ACE's loss leaves its depth
    free (zero gradient along the ray). The depth prior adds ``depth_prior`` per unit of |z - proxy_depth|
    and pulls it toward the proxy depth from either side; per cell it is part of the cell's term."""
    K = torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])[None]
    w2c = torch.eye(4)[:3][None]
    px = torch.tensor([[50.0, 50.0]])
    for z, toward in ((100.0, -1.0), (4.0, 1.0)):
        for prior in (0.0, 0.05):
            cfg = LossConfig(depth_prior=prior)
            pred = torch.tensor([[0.0, 0.0, z]], requires_grad=True)
            loss, valid = reprojection_loss(pred, px, w2c, K, 10.0, cfg)
            loss.backward()
            assert valid.all() and loss.item() == pytest.approx(prior * abs(z - cfg.proxy_depth))
            if prior == 0:
                assert pred.grad[0, 2].item() == pytest.approx(0.0)
            else:  # gradient descent moves z toward 10
                assert -pred.grad[0, 2].item() * toward == pytest.approx(prior)
            per_cell = reprojection_loss_per_cell(pred.detach(), px, w2c, K, 10.0, cfg)
            assert per_cell.item() == pytest.approx(loss.item())


def test_pnp_recovers_pose_with_outliers():
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    R = quat_wxyz_to_matrix([0.9, 0.1, -0.3, 0.2])
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R, [1.0, -2.0, 0.5]
    pix = np.stack([rng.uniform(0, 320, 600), rng.uniform(0, 240, 600)], 1)
    depth = rng.uniform(2, 30, 600)
    from export.conventions import backproject_depth
    X = backproject_depth(K, c2w, pix, depth)
    X[:300] += rng.normal(0, 20, (300, 3))  # 50 % outliers
    res = solve_pnp(pix, X, K, 320, 240)
    assert res.localized and res.inliers >= 295
    t_err, r_err = pose_errors(c2w, res.c2w_44)
    assert t_err < 1e-3 and r_err < 1e-2  # a few random outliers fall inside the 10 px threshold


def test_pnp_refuses_weak_evidence():
    rng = np.random.default_rng(1)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    res = solve_pnp(rng.uniform(0, 240, (400, 2)), rng.normal(0, 10, (400, 3)) + [0, 0, 20], K, 320, 240)
    assert not res.localized and res.c2w_44 is None and "inliers" in res.reason
    # Enough inliers in absolute terms but a small share of the cells is weak evidence too.
    K2 = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    pix = np.stack([rng.uniform(0, 320, 1000), rng.uniform(0, 240, 1000)], 1)
    from export.conventions import backproject_depth
    X = backproject_depth(K2, np.eye(4), pix, rng.uniform(2, 30, 1000))
    X[200:] += rng.normal(0, 20, (800, 3))  # 20 % inliers
    weak = solve_pnp(pix, X, K2, 320, 240)
    assert weak.inliers >= 150 and not weak.localized
    assert solve_pnp(pix, X, K2, 320, 240, PnPConfig(min_inlier_ratio=0.1)).localized


def test_pnp_tight_refinement_drops_biased_matches():
    """Half of the matches sit 8 px off in one direction: inside RANSAC's 10 px, they pull its pose;
    refining on the matches within 5 px (the default at 240 px: ACE's 10 px per 480) recovers the exact one."""
    from export.conventions import backproject_depth
    from mace_engine.localize.pnp import tight_refine_px

    rng = np.random.default_rng(3)
    K = np.array([[230.0, 0, 159.5], [0, 230.0, 119.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, 3] = [0.5, 0.2, -1.0]
    pix = np.stack([rng.uniform(0, 320, 600), rng.uniform(0, 240, 600)], 1)
    shift = np.where(np.arange(600)[:, None] < 300, [8.0, 0.0], [0.0, 0.0])
    X = backproject_depth(K, c2w, pix + shift, rng.uniform(5, 30, 600))
    assert tight_refine_px(PnPConfig(), 320, 240) == 5.0 and tight_refine_px(PnPConfig(), 640, 480) == 0.0
    loose = solve_pnp(pix, X, K, 320, 240, PnPConfig(refine_px=0.0))
    tight = solve_pnp(pix, X, K, 320, 240)
    assert loose.localized and tight.localized and tight.inliers == loose.inliers  # the guard sees RANSAC's count
    t_loose, _ = pose_errors(c2w, loose.c2w_44)
    t_tight, r_tight = pose_errors(c2w, tight.c2w_44)
    assert t_loose > 0.05 and t_tight < 1e-3 and r_tight < 1e-2, (t_loose, t_tight)


def test_rotation_error_has_no_acos_noise_floor():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for deg in (1e-4, 0.01, 1.0, 179.0):
        a = math.radians(deg)
        q = np.r_[math.cos(a / 2), math.sin(a / 2) * axis]
        assert rotation_error_deg(np.eye(3), quat_wxyz_to_matrix(q)) == pytest.approx(deg, rel=1e-6)
    s = summarize([{"localized": True, "t_err_cm": 3.0, "r_err_deg": 0.5, "timings_ms": {"total": 10.0}},
                   {"localized": False, "t_err_cm": None, "r_err_deg": None, "timings_ms": {"total": 20.0}}])
    assert s["pct_localized"] == 50.0 and s["pct_5cm_5deg"] == 50.0 and s["median_t_cm"] == math.inf


def test_map_file_round_trip_and_corruption(tmp_path):
    h = ExpertHead(HeadConfig(64, 32, 1, 3), torch.randn(3, 3))
    m = SceneMap(encoder={"spec": "xfeat", "channels": 64, "weights_sha256": "0" * 64}, short_side=240, experts=[h],
                 scene={"unit": "m", "mapping_cameras": []})
    path = tmp_path / "scene.mace"
    save_map(m, path)
    m2 = load_map(path)
    x = torch.randn(4, 64)
    assert torch.allclose(m2.experts[0].points(x), h.points(x), atol=0.05 * h.points(x).abs().max().item())
    assert m2.short_side == 240 and m2.experts[0].cfg == h.cfg
    cut = tmp_path / "cut.mace"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(MaceError, match="cut.mace: not a readable map file"):
        load_map(cut)
    other = tmp_path / "other.mace"
    torch.save({"hello": 1}, other)
    with pytest.raises(MaceError, match="not a .mace map"):
        load_map(other)
    # One bit flipped in a stored weight: torch.load reads the zip without its CRCs, so only the map's own
    # digest tells; so does a changed setting. A map saved without a digest (before them) still loads.
    data = path.read_bytes()
    weight = h.state_dict()["fc1.weight"].half().reshape(-1)[100:104].numpy().tobytes()
    assert data.count(weight) == 1
    flipped = tmp_path / "flipped.mace"
    flipped.write_bytes(data.replace(weight, bytes([weight[0] ^ 0x04]) + weight[1:]))
    with pytest.raises(MaceError, match="flipped.mace: map file is damaged"):
        load_map(flipped)
    d = torch.load(path, weights_only=True)
    assert d["digest"] == content_digest(d) and len(d["digest"]) == 64
    d["short_side"] = 241
    torch.save(d, tmp_path / "edited.mace")
    with pytest.raises(MaceError, match="edited.mace: map file is damaged"):
        load_map(tmp_path / "edited.mace")
    del d["digest"]
    torch.save(d, tmp_path / "old.mace")
    assert load_map(tmp_path / "old.mace").short_side == 241
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mace", "edited.mace", "flipped.mace", "old.mace",
                                                          "other.mace", "scene.mace"]  # no temp files


def test_decoder_centres_follow_the_camera_count():
    """At most one centre per 4 cameras; a handful of cameras gets ACE's single mean."""
    from mace_engine.train.mapping import decoder_centres, n_decoder_centres

    rng = np.random.default_rng(0)
    many, few = rng.normal(size=(400, 3)), rng.normal(size=(7, 3))
    assert decoder_centres(many, 50, 0).shape == (50, 3)
    assert decoder_centres(many[:100], 50, 0).shape == (25, 3)
    # the count `mace bench core` uses to map N = 50 and N = 1 once on a handful of photos
    assert [n_decoder_centres(c, n) for c, n in [(400, 50), (100, 50), (7, 50), (7, 1), (3, 1)]] == [50, 25, 1, 1, 1]
    torch.testing.assert_close(decoder_centres(few, 50, 0), torch.from_numpy(few.mean(0, keepdims=True)).float())


def test_feature_noise_default_follows_the_capture():
    """Noise for overlapping walks (more at low resolution), none for a handful of photos; an unresolved
    config is refused."""
    from mace_engine.train.mapping import auto_feature_noise
    from mace_engine.train.trainer import TrainConfig, train_head

    assert auto_feature_noise(160, 120) == 1.0 and auto_feature_noise(640, 240) == 0.3
    assert auto_feature_noise(7, 480) == 0.0 and auto_feature_noise(7, 120) == 0.0
    with pytest.raises(ValueError, match="feature_noise"):
        train_head(None, None, TrainConfig())
