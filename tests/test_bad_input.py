"""Bad input: a clear DatasetError naming the file; the CLI exits 2 with one line."""
import json
import shutil
import struct
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from mace_engine.data import load_capture
from mace_engine.data.images import read_rgb
from mace_engine.errors import DatasetError


def make_ace(root, n_train=2, n_test=1, size=(64, 48)):
    for split, n in (("train", n_train), ("test", n_test)):
        for sub in ("rgb", "poses", "calibration"):
            (root / split / sub).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            Image.fromarray(np.full((size[1], size[0], 3), 40 * i, np.uint8)).save(root / split / "rgb" / f"{i:04d}.png")
            pose = np.eye(4)
            pose[0, 3] = i
            np.savetxt(root / split / "poses" / f"{i:04d}.txt", pose)
            (root / split / "calibration" / f"{i:04d}.txt").write_text("50.0\n")
    return root


def expect_error(root, *fragments):
    with pytest.raises(DatasetError) as e:
        load_capture(root)
    msg = str(e.value)
    for frag in fragments:
        assert frag in msg, msg
    return msg


def test_valid_minimal_ace(tmp_path):
    cap = load_capture(make_ace(tmp_path))
    f = cap.frame("train/0000.png")
    # single focal length: principal point at the image centre, OpenCV convention
    assert np.allclose(f.K_33, [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])


def test_unpaired_file(tmp_path):
    root = make_ace(tmp_path)
    (root / "train" / "poses" / "0001.txt").unlink()
    expect_error(root, "0001.png", "unpaired", "train/poses")


def test_non_rigid_pose(tmp_path):
    root = make_ace(tmp_path)
    pose = np.eye(4)
    pose[0, 0] = 1.01
    np.savetxt(root / "train" / "poses" / "0000.txt", pose)
    expect_error(root, "0000.png", "not rigid")


def test_non_finite_pose(tmp_path):
    root = make_ace(tmp_path)
    pose = np.eye(4)
    pose[1, 3] = np.nan
    np.savetxt(root / "test" / "poses" / "0000.txt", pose)
    expect_error(root, "test/rgb/0000.png", "not a finite")


def test_bad_pose_file_and_focal(tmp_path):
    root = make_ace(tmp_path)
    (root / "train" / "poses" / "0000.txt").write_text("1 0 0\n0 1 0\n")
    expect_error(root, "train/poses/0000.txt", "expected 4x4")
    root2 = make_ace(tmp_path / "b")
    (root2 / "train" / "calibration" / "0001.txt").write_text("-3\n")
    expect_error(root2, "0001.png", "non-positive focal")


def test_empty_split(tmp_path):
    root = make_ace(tmp_path, n_test=0)
    expect_error(root, "'test' split is empty")


def test_unreadable_and_truncated_images(tmp_path):
    root = make_ace(tmp_path)
    (root / "train" / "rgb" / "0001.png").write_bytes(b"not an image")
    expect_error(root, "0001.png", "not a readable image")
    good = tmp_path / "good.jpg"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(good)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DatasetError, match="cut.jpg: unreadable or truncated"):
        read_rgb(cut)


def test_transforms_path_escape_and_absolute(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    frame = {"file_path": "../outside.png", "transform_matrix": np.eye(4).tolist()}
    (root / "transforms.json").write_text(json.dumps({"fl_x": 50, "w": 64, "h": 48, "frames": [frame]}))
    expect_error(root, "transforms.json", "escapes the dataset root")
    frame["file_path"] = "/etc/passwd"
    (root / "transforms.json").write_text(json.dumps({"fl_x": 50, "w": 64, "h": 48, "frames": [frame]}))
    expect_error(root, "is absolute")


def test_truncated_colmap_binary(tmp_path):
    root = tmp_path / "c"
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "sparse" / "0" / "cameras.bin").write_bytes(struct.pack("<Q", 2) + struct.pack("<iiQQ", 1, 1, 64, 48))
    (root / "sparse" / "0" / "images.bin").write_bytes(struct.pack("<Q", 0))
    expect_error(root, "cameras.bin", "truncated")


def _transforms(root, frames, **meta):
    root.mkdir(exist_ok=True)
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(root / "a.png")
    (root / "transforms.json").write_text(json.dumps({"fl_x": 50, "w": 64, "h": 48, **meta, "frames": frames}))
    return root


@pytest.mark.parametrize("frames, meta, words", [
    ([3], {}, "an entry of 'frames' is not an object"),
    ([{"file_path": "a.png", "transform_matrix": np.eye(4).tolist(), "fl_x": "wide"}], {}, "an intrinsic is not a usable number"),
    ([{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}], {"w": [64]}, "an intrinsic is not a usable number"),
    ([{"file_path": "a.png", "transform_matrix": np.eye(4).tolist(), "k1": float("nan")}], {}, "non-finite distortion"),
])
def test_transforms_values_of_the_wrong_kind(tmp_path, frames, meta, words):
    """Each names transforms.json (or the frame's image) and the problem; before, a raw TypeError,
    ValueError or AttributeError, or (NaN distortion) a capture whose undistorted images are NaN."""
    expect_error(_transforms(tmp_path / "ds", frames, **meta), words)


def test_text_files_that_are_not_utf8(tmp_path):
    """COLMAP text models, transforms.json and NVM files are read as UTF-8; other bytes name the file."""
    root = _transforms(tmp_path / "tf", [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}])
    (root / "transforms.json").write_bytes((root / "transforms.json").read_bytes().replace(b"a.png", b"\xe9.png"))
    expect_error(root, "transforms.json", "not UTF-8 text (byte 0xe9")
    model = tmp_path / "c" / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_bytes(b"# caf\xe9\n1 PINHOLE 64 48 50 50 32 24\n")
    (model / "images.txt").write_text("")
    expect_error(tmp_path / "c", "cameras.txt", "not UTF-8 text (byte 0xe9 at offset 5)")


def test_colmap_binary_point_count_past_the_end(tmp_path):
    """An image's 2D-point count larger than the file is a truncation error, not an OSError from seek."""
    model = tmp_path / "c" / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.bin").write_bytes(struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 1, 64, 48)
                                        + struct.pack("<4d", 50, 50, 32, 24))
    image = struct.pack("<idddddddi", 1, 1, 0, 0, 0, 0, 0, 0, 1) + b"a.png\0" + struct.pack("<Q", 2 ** 62)
    (model / "images.bin").write_bytes(struct.pack("<Q", 1) + image)
    expect_error(tmp_path / "c", "images.bin", "truncated", "'a.png'")


def test_unknown_layout(tmp_path):
    expect_error(tmp_path, "no known dataset layout")


def test_cli_bad_input_one_line_exit_2(tmp_path):
    root = make_ace(tmp_path)
    shutil.rmtree(root / "test" / "calibration")
    r = subprocess.run([sys.executable, "-m", "mace_engine", "info", str(root)], capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "calibration" in lines[0] and "error" in lines[0]
