"""Map -> info -> eval -> localize through the CLI on the tiny synthetic scene (real training)."""
import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

EVAL_SUMMARY_KEYS = {"n_frames", "pct_localized", "median_t_cm", "median_r_deg", "pct_5cm_5deg", "pct_10cm_5deg",
                     "pct_25cm_2deg", "latency_ms_median", "latency_ms_p90", "median_t_cm_unguarded",
                     "median_r_deg_unguarded"}
EVAL_FRAME_KEYS = {"name", "localized", "t_err_cm", "r_err_deg", "inliers", "expert", "c2w", "t_err_unguarded_cm",
                   "r_err_unguarded_deg"}


def mace(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "mace_engine", "--progress", "none", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_info_on_a_map(tiny_map):
    r = mace("info", str(tiny_map))
    assert r.returncode == 0, r.stderr
    assert "xfeat" in r.stdout and "MB" in r.stdout and "1 x head width 256" in r.stdout
    from mace_engine.precision import bf16_is_native

    assert ("700 iterations in bf16" if bf16_is_native() else "700 iterations in float32") in r.stdout, r.stdout
    assert "(keypoint refinement, softargmax sub-pixel keypoints)" in r.stdout, r.stdout
    s = json.loads(mace("info", str(tiny_map), "--json").stdout)
    # 50 centres asked, at most one per 4 cameras: the tiny scene's 160 mapping cameras give 40
    assert s["experts"] == 1 and s["decoder_centres"] == 40 and s["short_side"] == 120
    assert 1.0 < s["file_mb"] < 10.0
    # the content digest it was checked against, the one the file holds
    import torch

    assert s["digest_sha256"] == torch.load(tiny_map, weights_only=True)["digest"]
    assert f"content  SHA-256 {s['digest_sha256']} (checked)" in r.stdout


def test_eval_json_contract_and_pose_lines(tiny_map, tiny_scene, tmp_path):
    out, poses = tmp_path / "eval.json", tmp_path / "poses.txt"
    r = mace("eval", str(tiny_map), str(tiny_scene), "--split", "train", "--json", str(out), "--poses", str(poses))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert set(data["summary"]) >= EVAL_SUMMARY_KEYS
    assert all(set(f) >= EVAL_FRAME_KEYS for f in data["frames"])
    s = data["summary"]
    # A short (1000-iteration) run localizes most mapping frames; accuracy is the benchmark's business.
    # The bound leaves room for run-to-run spread (bf16 multithreaded training is not bit-reproducible)
    # and still fails a broken pipeline (0 %).
    assert s["pct_localized"] >= 50.0
    lines = poses.read_text().splitlines()
    assert len(lines) == s["n_frames"] and len(lines[0].split()) == 11
    ok = [f for f in data["frames"] if f["localized"]]
    assert all(f["t_err_cm"] is not None and f["inliers"] >= 50 for f in ok)
    # RANSAC's pose before the guard is scored for every frame it found one for; for a localized frame it
    # is the reported pose, and the unguarded median is never above the guarded one's inf-padded median.
    assert all(f["t_err_unguarded_cm"] == f["t_err_cm"] and f["r_err_unguarded_deg"] == f["r_err_deg"] for f in ok)
    assert all(f["t_err_unguarded_cm"] is not None for f in data["frames"] if f["inliers"] >= 4)
    assert s["median_t_cm_unguarded"] <= s["median_t_cm"]


def test_tiny_map_localizes_most_queries(tiny_map, tiny_scene, tmp_path):
    """The query walk (1.2 m beside the mapping walk, looking 10 degrees further out) on a map trained for
    700 iterations at 160x120, width 256: loose bounds a random or broken map fails by far (measured with the
    keypoint refinement over training seeds 0-2: 81-88 % localized, median 79-85 cm / 4.4-5.1 deg)."""
    out = tmp_path / "eval.json"
    r = mace("eval", str(tiny_map), str(tiny_scene), "--split", "test", "--json", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())["summary"]
    assert s["pct_localized"] >= 50.0, s
    assert s["median_t_cm"] < 500.0 and s["median_r_deg"] < 15.0, s


def test_localize_photos_and_blank_image(tiny_map, tiny_scene, tmp_path):
    spec = json.loads((tiny_scene / "scene.json").read_text())
    f = spec["frames"][0]["K"][0][0]
    photo = tiny_scene / "train" / "rgb" / "map_0000.png"
    blank = tmp_path / "blank.png"
    Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(blank)
    out = tmp_path / "poses.json"
    r = mace("localize", str(tiny_map), str(photo), str(blank), "--focal", str(f), "-o", str(out))
    assert r.returncode == 0, r.stderr
    rows = {row["name"]: row for row in json.loads(out.read_text())["frames"]}
    assert rows["blank.png"]["status"] == "not localized" and rows["blank.png"]["c2w"] is None
    assert rows["map_0000.png"]["status"] == "localized"
    assert np.array(rows["map_0000.png"]["c2w"]).shape == (4, 4)


def test_localize_reads_focal_from_exif(tiny_map, tiny_scene, tmp_path):
    """Without --focal / --intrinsics each photo's EXIF gives K; a photo without it is a one-line error."""
    spec = json.loads((tiny_scene / "scene.json").read_text())
    f = spec["frames"][0]["K"][0][0]
    photo = tmp_path / "map_0000.jpg"
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = round(f * np.hypot(36, 24) / np.hypot(160, 120))  # 35 mm equivalent
    Image.open(tiny_scene / "train" / "rgb" / "map_0000.png").convert("RGB").save(photo, quality=95, exif=exif)
    out = tmp_path / "poses.json"
    r = mace("localize", str(tiny_map), str(photo), "-o", str(out))
    assert r.returncode == 0, r.stderr
    (row,) = json.loads(out.read_text())["frames"]
    assert abs(row["K"][0][0] - f) < 0.02 * f and row["K"][0][2] == 79.5  # rounding of the 35 mm focal
    plain = tmp_path / "plain.png"
    Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(plain)
    r = mace("localize", str(tiny_map), str(plain), "-o", str(tmp_path / "p2.json"))
    assert r.returncode == 2 and "plain.png: no focal length in its EXIF" in r.stderr
    assert not (tmp_path / "p2.json").exists()


def test_progress_json_lines(tiny_map, tiny_scene, tmp_path):
    photo = tiny_scene / "test" / "rgb" / "query_0000.png"
    r = subprocess.run([sys.executable, "-m", "mace_engine", "--progress", "json", "localize", str(tiny_map), str(photo),
                        "--focal", "114.3", "-o", str(tmp_path / "p.json")], capture_output=True, text=True, timeout=300)
    events = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    assert {"progress", "result"} <= {e["event"] for e in events}
    assert events[-1]["event"] == "progress" and events[-1]["done"] == events[-1]["total"] == 1


def test_bad_map_file_fails_cleanly(tmp_path, tiny_scene):
    bad = tmp_path / "bad.mace"
    bad.write_bytes(b"PK\x03\x04 truncated")
    r = mace("eval", str(bad), str(tiny_scene))
    assert r.returncode == 2 and "bad.mace: not a readable map file" in r.stderr
