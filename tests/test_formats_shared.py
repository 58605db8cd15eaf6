"""All four formats on the shared real captures, cross-checked, including by pycolmap's own parser."""
import json
import math

import numpy as np
import pycolmap
import pytest

from export.conventions import c2w_opencv_to_opengl, quat_wxyz_to_matrix
from mace_engine.data import Capture, Frame, ReadOptions, load_capture
from mace_engine.data.readers import ace, cambridge, colmap, transforms
from tests.conftest import shared_path

STRECHA = ("fountain-P11", "Herz-Jesus-P8", "entry-P10")


def assert_same_frames(a: Capture, b: Capture, check_split=True, tol=1e-6):
    fa = {f.name: f for f in a.frames}
    fb = {f.name: f for f in b.frames}
    assert sorted(fa) == sorted(fb)
    for name, f in fa.items():
        g = fb[name]
        assert (f.width, f.height) == (g.width, g.height), name
        assert np.abs(f.K_33 - g.K_33).max() < tol, name
        assert np.abs(f.c2w_44 - g.c2w_44).max() < tol, name
        assert np.allclose(f.distortion.coeffs(), g.distortion.coeffs(), atol=tol), name
        if check_split:
            assert f.split == g.split, name


@pytest.mark.parametrize("scene", STRECHA)
def test_strecha_ace_layout(scene):
    cap = load_capture(shared_path("strecha", scene))
    assert cap.format == "ace" and cap.unit == "m"
    n = {"fountain-P11": 11, "Herz-Jesus-P8": 8, "entry-P10": 10}[scene]
    assert len(cap.frames) == n
    assert [f.name for f in cap.split("test")] == [f"test/{i:04d}.jpg" for i in range(1, n, 3)]
    f = cap.frame("train/0000.jpg")
    assert (f.width, f.height) == (720, 480)
    raw = np.loadtxt(shared_path("strecha", scene, "train", "poses", "0000.txt"))
    assert np.abs(f.c2w_44 - raw).max() < 1e-5  # rotation snapped onto SO(3)
    assert np.abs(f.c2w_44[:3, :3].T @ f.c2w_44[:3, :3] - np.eye(3)).max() < 1e-12


def test_fox_transforms():
    root = shared_path("fox")
    cap = load_capture(root)
    meta = json.loads((root / "transforms.json").read_text())
    assert cap.format == "transforms" and len(cap.frames) == len(meta["frames"]) == 67
    # Every 8th frame of the name-sorted list is a test frame.
    names = sorted(fr["file_path"] for fr in meta["frames"])
    assert [f.name for f in cap.split("test")] == names[::8]
    f = cap.frame("images/0001.jpg")
    assert (f.width, f.height) == (540, 960)  # portrait
    assert f.K_33[0, 2] == pytest.approx(meta["cx"] - 0.5) and f.K_33[1, 1] == pytest.approx(meta["fl_y"])
    assert f.distortion.k1 == pytest.approx(meta["k1"]) and f.distortion.p2 == pytest.approx(meta["p2"])
    raw_gl = np.array(next(fr for fr in meta["frames"] if fr["file_path"] == "images/0001.jpg")["transform_matrix"])
    assert np.allclose(c2w_opencv_to_opengl(f.c2w_44), raw_gl, atol=1e-12)
    assert len(load_capture(root, ReadOptions(test_every=5, test_offset=2)).split("test")) == len(names[2::5])


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
@pytest.mark.parametrize("source", ["strecha", "fox"])
def test_colmap_round_trip_and_pycolmap_agrees(tmp_path, source, binary):
    src = load_capture(shared_path("strecha", "fountain-P11") if source == "strecha" else shared_path("fox"))
    root = tmp_path / "colmap"
    (root / "images").mkdir(parents=True)
    for f in src.frames:
        link = root / "images" / f.name
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(f.image_path)
    colmap.write(src, root / "sparse" / "0", binary=binary)
    got = load_capture(root, ReadOptions(test_every=0), require_splits=("train",))
    assert got.format == "colmap"
    assert_same_frames(src, got, check_split=False)
    # pycolmap, an independent parser: one fixed world point lands on the same pixel (COLMAP's
    # convention is ours + 0.5) as our OpenCV-convention projection, for every frame.
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    X = src.camera_centers().mean(axis=0) + src.frames[0].c2w_44[:3, 2] * 5.0
    checked = 0
    for image in rec.images.values():
        f = got.frame(image.name)
        cam = rec.cameras[image.camera_id]
        Xc = image.cam_from_world() * X if callable(image.cam_from_world) else image.cam_from_world * X
        if Xc[2] <= 0:
            continue
        uv_colmap = np.asarray(cam.img_from_cam(np.asarray(Xc)[None, :] if np.ndim(Xc) == 1 else Xc)).reshape(-1)[:2]
        Xc_ours = np.linalg.inv(f.c2w_44) @ np.append(X, 1.0)
        xn = Xc_ours[:2] / Xc_ours[2]
        # apply the same distortion, then K (OpenCV convention)
        import cv2
        uv_ours = cv2.projectPoints(Xc_ours[None, :3], np.zeros(3), np.zeros(3), f.K_33, f.distortion.coeffs())[0].reshape(2)
        assert np.abs(uv_colmap - 0.5 - uv_ours).max() < 1e-6, image.name
        assert np.isfinite(xn).all()
        checked += 1
    assert len(rec.images) == len(src.frames) and checked >= len(src.frames) // 2


def test_transforms_round_trip(tmp_path):
    src = load_capture(shared_path("strecha", "Herz-Jesus-P8"))
    root = tmp_path / "tj"
    (root / "images").mkdir(parents=True)
    frames = []
    for f in src.frames:
        (root / "images" / f.name).parent.mkdir(parents=True, exist_ok=True)
        (root / "images" / f.name).symlink_to(f.image_path)
        frames.append(Frame(**{**f.__dict__, "image_path": root / "images" / f.name, "name": f"images/{f.name}"}))
    transforms.write(Capture(root, "ace", frames), root / "transforms.json")
    got = load_capture(root, ReadOptions(test_every=0), require_splits=("train",))
    assert_same_frames(Capture(root, "ace", frames), got, check_split=False)


def test_cambridge_round_trip_and_raw_projection(tmp_path):
    src = load_capture(shared_path("strecha", "entry-P10"))
    root = tmp_path / "cam"
    frames = []
    for f in src.frames:
        name = f"seq1/{f.name.replace('.jpg', '.png')}"
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).symlink_to(f.image_path)  # a JPEG behind a .png name: readers sniff content
        K = np.array([[f.K_33[0, 0], 0, (f.width - 1) / 2], [0, f.K_33[0, 0], (f.height - 1) / 2], [0, 0, 1]])
        frames.append(Frame(**{**f.__dict__, "name": name, "image_path": root / name, "K_33": K}))
    want = Capture(root, "ace", frames)
    cambridge.write(want, root)
    got = load_capture(root)
    assert got.format == "cambridge"
    assert_same_frames(want, got)
    # Raw Cambridge numbers: X_cam = R(q) (X - C), pixel = f * x / z + image centre.
    line = (root / "dataset_test.txt").read_text().splitlines()[3].split()
    C, q = np.array(line[1:4], float), np.array(line[4:8], float)
    f = got.frame(line[0])
    X = C + f.c2w_44[:3, 2] * 7.0 + f.c2w_44[:3, 0] * 1.5
    x = quat_wxyz_to_matrix(q) @ (X - C)
    u_raw = f.K_33[0, 0] * x[0] / x[2] + (f.width - 1) / 2
    Xc = np.linalg.inv(f.c2w_44) @ np.append(X, 1)
    assert u_raw == pytest.approx(f.K_33[0, 0] * Xc[0] / Xc[2] + f.K_33[0, 2], abs=1e-9)


def test_ace_write_read(tmp_path):
    src = load_capture(shared_path("fox"), ReadOptions(undistort=False))
    flat = Capture(src.root, src.format, [Frame(**{**f.__dict__, "name": f"{f.split}/{f.name.split('/')[-1]}"})
                                                  for f in src.frames])
    ace.write(flat, tmp_path / "ace")
    got = load_capture(tmp_path / "ace")
    assert_same_frames(flat, got)


def test_undistort_moves_a_point_to_its_pinhole_pixel():
    import cv2
    from mace_engine.data.images import undistort
    from mace_engine.data import Distortion

    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    dist = Distortion(k1=-0.25, k2=0.05, p1=0.001, p2=-0.002)
    pinhole_uv = np.array([280.0, 200.0])
    xn = np.linalg.solve(K, [*pinhole_uv, 1.0])
    distorted = cv2.projectPoints(xn[None], np.zeros(3), np.zeros(3), K, dist.coeffs())[0].reshape(2)
    img = np.zeros((240, 320, 3), np.uint8)
    cv2.circle(img, tuple(int(round(v)) for v in distorted), 2, (255, 255, 255), -1)
    out = undistort(img, K, dist)
    ys, xs = np.nonzero(out[:, :, 0] > 100)
    assert math.hypot(xs.mean() - pinhole_uv[0], ys.mean() - pinhole_uv[1]) < 1.0


def test_structure_baseline_localizes_fountain():
    from mace_engine.localize.structure_baseline import evaluate_structure

    r = evaluate_structure(load_capture(shared_path("strecha", "fountain-P11")))
    s = r["summary"]
    assert r["points"] > 1000 and s["pct_localized"] == 100.0 and s["median_t_cm"] < 5.0 and s["median_r_deg"] < 0.5
