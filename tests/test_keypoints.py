"""XFeat's keypoints as the mapping and the localizer detect them: the detection is XFeat's own, step for
step, and the sub-pixel fit moves only the pixels, toward where the keypoints really are (real XFeat)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mace_engine.bench.keypoint_precision import homography_errors
from mace_engine.encoders.keypoints import SUBPIXEL_METHODS, KeypointDetector, subpixel_offsets


def _blob_HW(cx: float, cy: float, H: int = 24, W: int = 32) -> torch.Tensor:
    y, x = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    return torch.exp(-((x - cx) ** 2 + (y - cy) ** 2) / 2.0)


@pytest.mark.parametrize("method", ["parabola", "softargmax"])
def test_subpixel_offsets_point_from_the_integer_peak_to_the_true_one(method):
    at = torch.tensor([[10, 7]])
    np.testing.assert_allclose(subpixel_offsets(_blob_HW(10, 7), at, method).numpy(), 0, atol=1e-6)
    dx, dy = subpixel_offsets(_blob_HW(10.3, 6.8), at, method)[0].tolist()
    assert 0.1 < dx <= 0.5 and -0.5 <= dy < -0.1, (dx, dy)  # toward the peak, never past the next pixel
    edge = subpixel_offsets(_blob_HW(0.2, 23.0), torch.tensor([[0, 23]]), method)  # the border replicates
    assert torch.isfinite(edge).all() and edge.abs().max() <= 0.5
    assert subpixel_offsets(_blob_HW(10.3, 6.8), at, "none").abs().max() == 0
    with pytest.raises(ValueError, match="subpixel"):
        subpixel_offsets(_blob_HW(10, 7), at, "quadratic")
    with pytest.raises(ValueError, match="subpixel"):
        KeypointDetector(subpixel="quadratic")


def _texture_HW3(seed: int, H: int = 960, W: int = 1280) -> np.ndarray:
    """Grey band-limited noise (two octaves, bicubic) at 4x the detection resolution: blobs and corners at
    every sub-pixel position, as photos have them (random polygons give XFeat fewer, blunter peaks)."""
    rng = np.random.default_rng(seed)
    coarse, fine = (cv2.resize(rng.normal(0, 1, (H // f, W // f)).astype(np.float32), (W, H),
                               interpolation=cv2.INTER_CUBIC) for f in (16, 4))
    grey = np.clip(128 + 50 * coarse + 25 * fine, 0, 255).astype(np.uint8)
    return np.dstack([grey, grey, grey])


def test_subpixel_keypoints_sit_nearer_where_a_known_homography_sends_them():
    """Two views of a textured plane (one warped by a known homography, both reduced 4x by area): the
    keypoints' nearest detections lie nearer the homography's prediction with the fit (here median 0.74 px
    without, 0.62 "parabola", 0.55 "softargmax"; on photos, Strecha and fox, 0.74 / 0.64 / 0.59 px:
    ``mace bench keypoints``, whose measurement this is)."""
    rng = np.random.default_rng(0)
    dets = {m: KeypointDetector(subpixel=m) for m in SUBPIXEL_METHODS}
    errs = {m: [] for m in dets}
    for seed in range(2):
        im = _texture_HW3(seed)
        a, sc = np.radians(rng.uniform(-8, 8)), rng.uniform(0.9, 1.1)
        c = np.array([[1, 0, -640], [0, 1, -480], [0, 0, 1.0]])
        R = np.array([[sc * np.cos(a), -sc * np.sin(a), rng.uniform(-3, 3)],
                      [sc * np.sin(a), sc * np.cos(a), rng.uniform(-3, 3)], [0, 0, 1]])
        H = np.linalg.inv(c) @ R @ c
        for m, det in dets.items():
            errs[m].append(homography_errors(det, im, H, 4.0))
    med = {m: float(np.median(np.concatenate(e))) for m, e in errs.items()}
    assert min(len(np.concatenate(e)) for e in errs.values()) > 300, {m: len(np.concatenate(e)) for m, e in errs.items()}
    assert med["softargmax"] < 0.85 * med["none"] and med["parabola"] < 0.95 * med["none"], med


def test_keypoint_bench_writes_a_row_per_method_and_names_a_bad_folder(tiny_scene: Path, tmp_path: Path):
    """``mace bench keypoints`` end to end on the tiny scene's photos (its precision claim is the test above)."""
    import json
    import subprocess
    import sys

    from mace_engine.bench.keypoint_precision import run_keypoint_bench
    from mace_engine.errors import DatasetError, MaceError

    out = tmp_path / "kp.json"
    r = subprocess.run([sys.executable, "-m", "mace_engine", "bench", "keypoints", str(tiny_scene / "train" / "rgb"),
                        "--short-side", "120", "--pairs", "1", "--stride", "40", "--json", str(out),
                        "--markdown", str(tmp_path / "kp.md")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["view_pairs"] == 4 and [row["subpixel"] for row in data["rows"]] == list(SUBPIXEL_METHODS)
    for row in data["rows"]:
        assert row["keypoints"] > 20 and 0 < row["median_px"] < 1.5 and row["rms_px"] <= 1.5, row
    assert "| softargmax |" in (tmp_path / "kp.md").read_text()
    r = subprocess.run([sys.executable, "-m", "mace_engine", "bench", "keypoints", str(tmp_path), "--stride", "0"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--stride must be >= 1, got 0" in r.stderr, r.stderr
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"no photos in it \(\.bmp / \.jpeg / \.jpg / \.png / \.tif / \.tiff / \.webp\)"):
        run_keypoint_bench([tmp_path / "empty"])
    cv2.imwrite(str(tmp_path / "empty" / "grey.png"), np.full((120, 160, 3), 128, np.uint8))
    with pytest.raises(MaceError, match="no keypoint of 1 photos found its partner"):
        run_keypoint_bench([tmp_path / "empty"], short_side=120, pairs_per_image=1)


def test_detection_is_xfeats_own_and_the_fit_moves_only_the_pixels(tiny_scene: Path):
    from mace_engine.data import load_capture
    from mace_engine.data.images import load_frame_image

    image, _ = load_frame_image(load_capture(tiny_scene).split("train")[0], None)
    det = KeypointDetector()
    x = torch.from_numpy(image).permute(2, 0, 1).float()[None] / 255.0
    ref = det.xfeat.detectAndCompute(x, top_k=det.top_k, detection_threshold=det.threshold)[0]
    kp, desc = det(image)
    assert len(kp) > 50
    np.testing.assert_array_equal(kp, ref["keypoints"].numpy().astype(np.float64))
    np.testing.assert_array_equal(desc, ref["descriptors"].numpy().astype(np.float16))
    H, W = image.shape[:2]
    r = np.array([W / (W // 32 * 32), H / (H // 32 * 32)])  # XFeat detects at multiples of 32
    for m in ("parabola", "softargmax"):
        kp_m, desc_m = KeypointDetector(subpixel=m)(image)
        np.testing.assert_array_equal(desc_m, desc)
        moved = np.abs(kp_m - kp)
        assert (moved <= 0.5 * r + 0.5 * (r - 1) + 1e-4).all() and moved.mean() > 0.05, moved.max(0)


def test_the_localizer_detects_as_the_map_was_triangulated_unless_told(tiny_map: Path, tiny_scene: Path):
    """The map records its triangulation's sub-pixel fit; the refinement's query keypoints use it, or
    ``RefineConfig.subpixel`` where set (scripts/subpixel_pose.py compares the two on one map)."""
    from mace_engine.data import load_capture
    from mace_engine.data.images import load_frame_image
    from mace_engine.encoders import encoder_from_info
    from mace_engine.localize.localizer import Localizer
    from mace_engine.localize.refine import RefineConfig
    from mace_engine.model.mapfile import load_map

    m = load_map(tiny_map)
    assert m.map_config["triangulation"]["subpixel"] == "softargmax"  # the default
    images = [load_frame_image(f, m.short_side) for f in load_capture(tiny_scene).split("test")]
    enc = encoder_from_info(m.encoder)
    old = dataclasses.replace(m, config={**m.config, "map": {k: v for k, v in m.map_config.items()
                                                              if k != "triangulation"}})
    for mp, refine, want in ((m, RefineConfig(), "softargmax"), (m, RefineConfig(subpixel="none"), "none"),
                             (old, RefineConfig(), "none")):  # a map from before the key: XFeat's integer peaks
        loc = Localizer(mp, enc, refine=refine)
        for image, K in images:  # the detector is made on the first refinement (a frame with a RANSAC pose)
            loc.localize(image, K)
            if loc._detector is not None:
                break
        assert loc._detector is not None and loc._detector.subpixel == want
