"""The splat head end to end on the tiny scene (real map, real training), metrics against references,
degenerate inputs."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from export.io import read_splats
from mace_engine.render import Gaussians, render
from mace_engine.splat.metrics import psnr, ssim


def ssim_reference(a_HW3: np.ndarray, b_HW3: np.ndarray) -> float:
    """Wang et al. 2004 with a separable Gaussian window (11, sigma 1.5), valid region only, float64."""
    x = np.arange(11) - 5
    g = np.exp(-x ** 2 / (2 * 1.5 ** 2))
    g /= g.sum()

    def blur(img):
        out = np.apply_along_axis(lambda r: np.convolve(r, g, mode="valid"), 1, img)
        return np.apply_along_axis(lambda c: np.convolve(c, g, mode="valid"), 0, out)

    C1, C2 = 0.01 ** 2, 0.03 ** 2
    vals = []
    for c in range(3):
        a, b = a_HW3[..., c].astype(np.float64), b_HW3[..., c].astype(np.float64)
        ma, mb = blur(a), blur(b)
        va, vb, cov = blur(a * a) - ma ** 2, blur(b * b) - mb ** 2, blur(a * b) - ma * mb
        vals.append(((2 * ma * mb + C1) * (2 * cov + C2) / ((ma ** 2 + mb ** 2 + C1) * (va + vb + C2))).mean())
    return float(np.mean(vals))


def test_metrics_match_references():
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(40, 50, 3)).astype(np.float32)
    b = np.clip(a + rng.normal(scale=0.1, size=a.shape), 0, 1).astype(np.float32)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    assert psnr(ta, tb) == pytest.approx(-10 * math.log10(np.mean((a.astype(np.float64) - b) ** 2)), rel=1e-6)
    assert ssim(ta, tb) == pytest.approx(ssim_reference(a, b), abs=1e-4)
    assert ssim(ta, ta) == pytest.approx(1.0, abs=1e-6) and psnr(ta, ta) == float("inf")


def _gaussians(means):
    n = len(means)
    return Gaussians(torch.tensor(means, dtype=torch.float32).reshape(n, 3), torch.tensor([[1.0, 0, 0, 0]] * n).reshape(n, 4),
                     torch.full((n, 3), 0.05), torch.full((n,), 0.8), torch.full((n, 1, 3), 0.5))


def test_degenerate_inputs_render_without_crashing():
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    bg = torch.tensor([0.1, 0.2, 0.3])
    empty = render(_gaussians(np.zeros((0, 3))), torch.eye(4), K, 32, 24, background_3=bg)
    assert empty.n_visible == 0 and torch.allclose(empty.image_HW3, bg.expand(24, 32, 3))
    good = _gaussians([[0.0, 0.0, 3.0]])
    bad = _gaussians([[0.0, 0.0, 3.0], [0.0, 0.0, -3.0], [float("nan"), 0.0, 3.0]])  # + behind camera + NaN
    bad.means_N3.requires_grad_(True)
    a = render(good, torch.eye(4), K, 32, 24, background_3=bg)
    b = render(bad, torch.eye(4), K, 32, 24, background_3=bg)
    assert b.n_visible == 1
    torch.testing.assert_close(a.image_HW3, b.image_HW3)
    b.image_HW3.sum().backward()
    assert torch.isfinite(bad.means_N3.grad).all() and bad.means_N3.grad[0].abs().sum() > 0


def test_head_gradients_flow_and_training_lowers_the_loss(tiny_map, tiny_scene):
    from mace_engine.data import load_capture
    from mace_engine.encoders import encoder_from_info
    from mace_engine.localize.localizer import Localizer
    from mace_engine.model.mapfile import load_map
    from mace_engine.splat.head import GaussianHead, GaussianHeadConfig
    from mace_engine.splat.train import SplatConfig, render_view, splat_loss, train_gaussian_head, view_gaussians
    from mace_engine.splat.views import make_view

    m = load_map(tiny_map)
    loc = Localizer(m, encoder_from_info(m.encoder))
    frames = load_capture(tiny_scene).split("train")
    views = [make_view(loc, f) for f in frames[:: len(frames) // 3][:3]]
    v = views[0]
    torch.manual_seed(0)
    head = GaussianHead(GaussianHeadConfig(in_channels=v.feats_Chw.shape[0]))
    torch.nn.init.normal_(head.out.weight, std=1e-3)  # the zero-initialised output layer passes no gradient back
    g = view_gaussians(head, v)
    assert g.means_N3.shape == (v.size[0] * v.size[1], 3)
    loss = splat_loss(render_view(g, v).image_HW3, v.image_3HW.permute(1, 2, 0), 0.2)
    loss.backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    head = GaussianHead(GaussianHeadConfig(in_channels=v.feats_Chw.shape[0]))

    def mean_loss():
        with torch.no_grad():
            return float(np.mean([splat_loss(render_view(view_gaussians(head, w), w).image_HW3,
                                             w.image_3HW.permute(1, 2, 0), 0.2) for w in views]))

    before = mean_loss()
    hist = train_gaussian_head(head, views, SplatConfig(minutes=10, max_steps=25))
    assert len(hist) == 25
    assert mean_loss() < 0.9 * before


def test_splat_cli_writes_everything(tiny_splat_head):
    # The fixture's capture has no scene.json, as a user's comes: no recorded up axis, so the splat files must
    # carry the one its cameras imply (+z for this town), not an OpenCV-style -y guess.
    out = tiny_splat_head
    m = json.loads((out / "metrics.json").read_text())
    assert {"input_view", "heldout_view", "train_s", "n_gaussians"} <= set(m)
    assert m["input_view"]["psnr"] > 15 and 0 < m["heldout_view"]["ssim"] <= 1
    # merged.ply itself, what a viewer shows: each view also holds the other views' Gaussians, so it is below
    # the views' own splats at their own poses
    assert m["merged_input_view"]["n"] == m["merged_heldout_view"]["n"] == 2
    assert 5 < m["merged_input_view"]["psnr"] < m["input_view"]["psnr"], m
    merged, _ = read_splats(out / "merged.ply")
    assert len(merged) == m["n_gaussians"] > 1000
    # fused first: each view loses what a neighbour sees with a finer pixel (2 % here: the tiny views overlap little)
    assert m["fusion"]["tolerance"] == 0.05 and m["n_gaussians"] <= m["fusion"]["kept"] < m["fusion"]["of"], m
    # then polished against the mapping views: the file is what scored, better at the input views than before
    p = m["polish"]
    assert p["minutes"] == 0.25 and p["steps"] >= 1 and p["before"]["n_gaussians"] >= m["n_gaussians"], p
    assert 0 < p["drawn_median"] < 1, p  # the tiny town's views each see a part of it
    assert m["merged_input_view"]["psnr"] > p["before"]["merged_input_view"]["psnr"], (m, p)
    assert merged.meta["up"] == "+z", merged.meta  # so a glTF / USD export of it stands upright
    assert len(list((out / "views").glob("*.ply"))) >= 1
    from PIL import Image

    w, h = Image.open(out / "input_view.png").size
    assert w == 3 * 160 and h == 120


def test_per_scene_3dgs_baseline_fits_its_views_and_scores(tiny_map, tiny_scene):
    """The baseline of ``mace bench splat`` and the demo's PSNR-vs-time figure: Adam on every Gaussian
    parameter from the localizer's points; its training PSNR must rise and its row must be complete."""
    from mace_engine.bench.splat_speed import run_baseline
    from mace_engine.data import load_capture
    from mace_engine.encoders import encoder_from_info
    from mace_engine.localize.localizer import Localizer
    from mace_engine.model.mapfile import load_map
    from mace_engine.splat.train import SplatConfig
    from mace_engine.splat.views import make_view

    m = load_map(tiny_map)
    loc = Localizer(m, encoder_from_info(m.encoder))
    capture = load_capture(tiny_scene)
    frames = capture.split("train")
    views = [make_view(loc, f) for f in frames[:: len(frames) // 3][:3]]
    tests = [make_view(loc, capture.split("test")[0])]
    row, hist = run_baseline(views, views[:2], tests, SplatConfig(minutes=10, max_steps=40))
    assert row["steps"] == len(hist) == 40
    assert row["n_gaussians"] > 1000
    assert row["input_psnr"] > 12 and 0 < row["heldout_ssim"] <= 1
    first, last = np.mean([h["psnr"] for h in hist[:8]]), np.mean([h["psnr"] for h in hist[-8:]])
    assert last > first + 0.5, (first, last)


def _localize(tiny_map, images, out, *extra):
    K = images[0].parents[1] / "calibration" / f"{images[0].stem}.txt"
    return subprocess.run([sys.executable, "-m", "mace_engine", "--progress", "none", "localize", str(tiny_map),
                           *map(str, images), "--intrinsics", str(K), "-o", str(out), *map(str, extra)],
                          capture_output=True, text=True, timeout=600)


def test_localize_turns_each_localized_photo_into_splats(tiny_map, tiny_scene, tiny_splat_head, tmp_path):
    """``mace localize --splat-head``: one PLY per localized photo (one Gaussian per working-resolution pixel, in
    the map's world, upright by its axis), none for a photo it does not localize; rendered at the photo's
    localized pose, the splats give the photo back (a wrong pose convention or expert would not)."""
    from PIL import Image

    from mace_engine.data import Frame
    from mace_engine.data.images import load_frame_image
    from mace_engine.splat.merge import from_splat_set

    images = sorted((tiny_scene / "test" / "rgb").iterdir())[:3]
    blank = tmp_path / "blank.png"
    Image.new("RGB", Image.open(images[0]).size, (128, 128, 128)).save(blank)
    (tmp_path / "merged.png").write_bytes(images[1].read_bytes())  # a photo named like the merged file
    out = tmp_path / "out" / "poses.json"
    r = _localize(tiny_map, [*images, tmp_path / "merged.png", blank], out, "--splat-head",
                  tiny_splat_head / "gaussian_head.pt")
    assert r.returncode == 0, r.stderr[-3000:]
    poses = json.loads(out.read_text())
    frames = poses["frames"]
    assert [f["localized"] for f in frames][-1] is False and "splats" not in frames[-1]
    assert all(("splats" in f) == f["localized"] for f in frames) and sum(f["localized"] for f in frames) >= 2
    assert frames[3]["localized"] and frames[3]["splats"] == "poses_splats/merged_2.ply", frames[3]
    for f in frames[:-2]:
        if not f["localized"]:
            continue
        assert f["splats"] == f"poses_splats/{Path(f['name']).stem}.ply"
        s, _ = read_splats(out.parent / f["splats"])
        assert len(s) == 160 * 120 and s.meta == {"unit": "m", "up": "+z"}, (len(s), s.meta)
        frame = Frame(f["name"], "test", Path(f["image"]), f["width"], f["height"], np.array(f["K"]), np.eye(4))
        img, K = load_frame_image(frame, 120)
        g = from_splat_set(s)
        target = torch.as_tensor(img, dtype=torch.float32) / 255
        c2w = torch.as_tensor(np.array(f["c2w"]), dtype=torch.float32)
        at_pose = psnr(render(g, c2w, torch.as_tensor(K, dtype=torch.float32), 160, 120).image_HW3.clamp(0, 1), target)
        moved = c2w.clone()
        moved[:3, 3] += 2.0 * c2w[:3, 0]  # 2 m to the camera's right
        off_pose = psnr(render(g, moved, torch.as_tensor(K, dtype=torch.float32), 160, 120).image_HW3.clamp(0, 1), target)
        assert at_pose > 30 and at_pose > off_pose + 10, (f["name"], at_pose, off_pose)
    # merged.ply: every photo's splats, one per voxel, as one merge of them all would give (read one at a time);
    # photos are not fused unless asked
    from mace_engine.splat.merge import merge_views

    assert poses["merged_splats"] == "poses_splats/merged.ply" and poses["merge_voxel"] > 0
    assert poses["fuse_tolerance"] == 0
    merged, _ = read_splats(out.parent / poses["merged_splats"])
    parts = [from_splat_set(read_splats(out.parent / f["splats"])[0]) for f in frames if "splats" in f]
    once = merge_views(parts, poses["merge_voxel"])
    assert len(merged) == poses["merged_gaussians"] == len(once.opacities_N) < sum(len(p.opacities_N) for p in parts)
    assert np.array_equal(merged.positions_N3, once.means_N3.numpy()) and merged.meta == {"unit": "m", "up": "+z"}
    # the photo copied under another name lands on the same Gaussians: the merge keeps one of each pair
    assert len(merged) <= sum(len(p.opacities_N) for p in parts) - len(parts[1].opacities_N) * 0.9
    assert sorted(p.name for p in (out.parent / "poses_splats").iterdir()) == sorted(
        [Path(f["splats"]).name for f in frames if "splats" in f] + ["merged.ply"])
    # fused when asked: fewer Gaussians than that merge, each of them one of the photos' own
    fused_out = tmp_path / "fused" / "poses.json"
    r = _localize(tiny_map, [*images, tmp_path / "merged.png"], fused_out, "--splat-head", tiny_splat_head,
                  "--fuse-tolerance", "0.05")
    assert r.returncode == 0, r.stderr[-3000:]
    fused_poses = json.loads(fused_out.read_text())
    fused, _ = read_splats(fused_out.parent / fused_poses["merged_splats"])
    own = [read_splats(fused_out.parent / f["splats"])[0] for f in fused_poses["frames"] if "splats" in f]
    unfused = merge_views([from_splat_set(x) for x in own], fused_poses["merge_voxel"])
    assert fused_poses["fuse_tolerance"] == 0.05
    assert len(fused) == fused_poses["merged_gaussians"] < len(unfused.opacities_N)
    every = {tuple(x) for x in np.concatenate([x.positions_N3 for x in own]).tolist()}
    assert all(tuple(x) in every for x in fused.positions_N3.tolist())


def test_photo_splat_files_merge_in_chunks_as_all_at_once(tmp_path):
    """``merge_photo_files`` merges a chunk of files at a time into the set so far; whatever the chunk (one
    file, several, all), the result is one merge of every file at once, and overlapping files lose Gaussians."""
    from export.io import write_splats
    from export.splats import SplatSet
    from mace_engine.splat.merge import from_splat_set, merge_views
    from mace_engine.splat.photos import merge_photo_files

    rng = np.random.default_rng(0)
    files = []
    for i in range(5):
        n = 3000
        q = rng.normal(size=(n, 4))
        s = SplatSet(rng.uniform(0, 1, (n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True),
                     rng.uniform(0.01, 0.02, (n, 3)), rng.uniform(0, 1, n), rng.normal(size=(n, 1, 3)), {})
        files.append(tmp_path / f"{i}.ply")
        write_splats(files[-1], s)
    once = merge_views([from_splat_set(read_splats(f)[0]) for f in files], 0.05)
    assert len(once.opacities_N) < 0.95 * 5 * 3000 * 0.95  # opacity < 0.05 dropped, then shared voxels
    for chunk in (1, 3000, 7000, 10 ** 9):
        m = merge_photo_files(files, 0.05, {"unit": "m"}, chunk=chunk)
        assert np.array_equal(m.positions_N3, once.means_N3.numpy()) and m.meta == {"unit": "m"}, chunk
        assert np.array_equal(m.sh_NK3, once.sh_NK3.numpy()), chunk


def test_eval_scores_the_photo_splats(tiny_map, tiny_scene, tiny_splat_head, tmp_path):
    """``mace eval --splat-head``: each localized frame's splats at its localized and its true pose, and every
    frame held out, drawn from its two nearest other localized frames' merged splats (never its own)."""
    out = tmp_path / "ev.json"
    r = subprocess.run([sys.executable, "-m", "mace_engine", "--progress", "none", "eval", str(tiny_map), str(tiny_scene),
                        "--splat-head", str(tiny_splat_head), "--json", str(out)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "photo splats: at localized pose" in r.stdout, r.stdout
    result = json.loads(out.read_text())
    ps, localized = result["photo_splats"], {f["name"] for f in result["frames"] if f["localized"]}
    s = ps["summary"]
    assert s["at_localized_pose"]["n"] == s["at_true_pose"]["n"] == len(localized) >= 2
    assert s["held_out"]["n"] == len(result["frames"])
    assert s["at_localized_pose"]["psnr"] > 30 and s["at_localized_pose"]["covered"] > 0.99
    assert s["held_out"]["psnr"] < s["at_localized_pose"]["psnr"] - 10  # its own splats would give it back
    for f in ps["frames"]:
        assert ("at_true_pose" in f) == (f["name"] in localized)
        assert len(f["held_out"]["from"]) == 2 and f["name"] not in f["held_out"]["from"]
        assert set(f["held_out"]["from"]) <= localized


def test_photo_splats_refuse_a_bad_head_and_a_folder_they_would_replace(tiny_map, tiny_scene, tiny_splat_head,
                                                                       tmp_path):
    images = sorted((tiny_scene / "test" / "rgb").iterdir())[:1]
    out = tmp_path / "poses.json"
    r = _localize(tiny_map, images, out, "--splat-head", tiny_map)  # a map is not a head
    assert r.returncode != 0 and "not a Gaussian head" in r.stderr and str(tiny_map) in r.stderr, r.stderr
    (tmp_path / "cut.pt").write_bytes((tiny_splat_head / "gaussian_head.pt").read_bytes()[:5000])  # truncated
    r = _localize(tiny_map, images, out, "--splat-head", tmp_path / "cut.pt")
    assert r.returncode != 0 and "not a readable Gaussian head" in r.stderr and "cut.pt" in r.stderr, r.stderr
    r = _localize(tiny_map, images, out, "--splat-head", tmp_path / "nowhere")
    assert r.returncode != 0 and "no Gaussian head there" in r.stderr, r.stderr
    # the default folder would be replaced as a whole: one holding `mace splat`'s own files is refused, intact
    before = sorted(p.name for p in tiny_splat_head.iterdir())
    r = _localize(tiny_map, images, out, "--splat-head", tiny_splat_head, "--splat-dir", tiny_splat_head)
    assert r.returncode != 0 and "give another --splat-dir" in r.stderr, r.stderr
    assert sorted(p.name for p in tiny_splat_head.iterdir()) == before and not out.exists()
    for bad in (["--fuse-tolerance", "-0.1"], ["--fuse-tolerance", "nan"], ["--fuse-neighbours", "0"],
                ["--polish-minutes", "-1"], ["--polish-minutes", "inf"]):
        r = _localize(tiny_map, images, out, "--splat-head", tiny_splat_head, *bad)
        assert r.returncode != 0 and bad[0] in r.stderr and "Traceback" not in r.stderr, (bad, r.stderr)
    r = _localize(tiny_map, images, out, "--polish-minutes", "1")  # nothing to polish without splats
    assert r.returncode != 0 and "--splat-head" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not out.exists()


def test_localize_polishes_the_photos_merge_when_asked(tiny_map, tiny_scene, tiny_splat_head, tmp_path):
    """``mace localize --splat-head --polish-minutes M``: the photos' merged.ply optimised against the photos
    at their localized poses; poses.json records it, and the file as written scores what the record says,
    above the merge before polishing. Without the option nothing is polished (the default stays feed-forward)."""
    from mace_engine.data import Frame
    from mace_engine.data.images import load_frame_image
    from mace_engine.splat.merge import from_splat_set

    images = sorted((tiny_scene / "test" / "rgb").iterdir())[:3]
    out = tmp_path / "polished" / "poses.json"
    r = _localize(tiny_map, images, out, "--splat-head", tiny_splat_head, "--polish-minutes", "0.2")
    assert r.returncode == 0, r.stderr[-3000:]
    poses = json.loads(out.read_text())
    p, localized = poses["polish"], [f for f in poses["frames"] if f["localized"]]
    assert len(localized) >= 2 and p["photos"] == len(localized) and p["minutes"] == 0.2 and p["steps"] >= 5, p
    assert p["psnr_after"] > p["psnr_before"] + 0.5, p
    assert "polished" in r.stdout and f"{p['psnr_after']:.2f} dB" in r.stdout, r.stdout
    merged = from_splat_set(read_splats(out.parent / poses["merged_splats"])[0])
    assert len(merged.opacities_N) == poses["merged_gaussians"] <= p["n_before"]
    scores = []
    for f in localized:  # up to 4 photos are scored: here every localized one
        frame = Frame(f["name"], "test", Path(f["image"]), f["width"], f["height"], np.array(f["K"]), np.eye(4))
        img, K = load_frame_image(frame, 120)
        c2w = torch.as_tensor(np.array(f["c2w"]), dtype=torch.float32)
        o = render(merged, c2w, torch.as_tensor(K, dtype=torch.float32), 160, 120)
        scores.append(psnr(o.image_HW3.clamp(0, 1), torch.as_tensor(img, dtype=torch.float32) / 255))
    assert abs(np.mean(scores) - p["psnr_after"]) < 0.05, (scores, p)
    plain = tmp_path / "plain" / "poses.json"
    assert _localize(tiny_map, images, plain, "--splat-head", tiny_splat_head).returncode == 0
    assert json.loads(plain.read_text())["polish"]["steps"] == 0
