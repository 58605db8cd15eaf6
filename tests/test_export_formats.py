"""Splat and camera assets: every format written, read back by real parsers (plyfile, pygltflib, USD) and
checked by real validators (Khronos glTF-Validator, UsdValidation)."""
from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from export import sh
from export.cameras import CameraRecord
from export.conventions import y_up_rotation
from export.errors import AssetError
from export.gltf import gltf_json
from export.io import read_splats, write_splats
from export.splats import SplatSet
from export.usd import validate_usd
from tests.damage import damaged_bytes

REPO = Path(__file__).resolve().parents[1]
VALIDATOR = REPO / ".tools" / "node_modules" / "gltf-validator"
FORMATS = ["ply", "glb", "gltf", "usda", "usdc", "usdz"]


def random_splats(n: int = 500, degree: int = 0, seed: int = 0) -> SplatSet:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return SplatSet(rng.normal(size=(n, 3)) * 5, q, rng.uniform(0.01, 0.5, (n, 3)), rng.uniform(0.01, 0.99, n),
                    rng.normal(size=(n, sh.n_coeffs(degree), 3)) * 0.5).checked()


def a_camera() -> CameraRecord:
    """A camera at (10, -2, 1.7) looking along world +x (z up world), image 160 x 120."""
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2] = [0, -1, 0], [0, 0, -1], [1, 0, 0]  # right, down, forward
    c2w[:3, 3] = [10, -2, 1.7]
    K = np.array([[120.0, 0, 81.5], [0, 121.0, 58.5], [0, 0, 1]])
    return CameraRecord("IMG 0001.jpg", K, 160, 120, c2w, inliers=321, expert=2)


def assert_same(a: SplatSet, b: SplatSet, tol: float = 2e-6):
    assert len(a) == len(b) and a.sh_degree == b.sh_degree
    np.testing.assert_allclose(a.positions_N3, b.positions_N3, atol=tol * 10, rtol=tol)
    sign = np.sign((a.rotations_N4 * b.rotations_N4).sum(axis=1))[:, None]  # q and -q are the same rotation
    np.testing.assert_allclose(a.rotations_N4, sign * b.rotations_N4, atol=tol)
    np.testing.assert_allclose(a.scales_N3, b.scales_N3, rtol=tol, atol=1e-9)
    np.testing.assert_allclose(a.opacities_N, b.opacities_N, rtol=tol, atol=1e-7)
    np.testing.assert_allclose(a.sh_NK3, b.sh_NK3, atol=tol)


@pytest.mark.parametrize("degree", [0, 3])
@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_every_format(tmp_path, fmt, degree):
    s = random_splats(degree=degree)
    cam = a_camera()
    path = tmp_path / f"scene.{fmt}"
    write_splats(path, s, [cam], up="+z")
    r, cams = read_splats(path)
    assert_same(s, r)
    assert r.meta["up"] == "+z"
    if fmt != "ply":
        (c,) = cams
        assert c.name == cam.name and c.inliers == 321 and c.expert == 2 and (c.width, c.height) == (160, 120)
        np.testing.assert_allclose(c.c2w_44, cam.c2w_44, atol=1e-9)
        np.testing.assert_allclose(c.K_33, cam.K_33, atol=1e-9)


@pytest.mark.parametrize("fmt", ["ply", "glb", "usda"])
def test_an_assumed_up_axis_is_not_recorded(tmp_path, fmt):
    """Splats from a tool that says no up axis, written without cameras: -y orients the Y-up formats, but
    the file does not record it as known, so exporting it later with the capture's cameras stands it by
    theirs (a recorded -y would win over them and lay a z-up capture on its side)."""
    s = random_splats()
    assert write_splats(tmp_path / f"a.{fmt}", s) == "-y"
    r, _ = read_splats(tmp_path / f"a.{fmt}")
    assert "up" not in r.meta, r.meta
    assert_same(s, r)  # the Y-up formats' rotation (-y: a half turn about x) is undone on reading
    assert write_splats(tmp_path / "b.glb", r, [a_camera()]) == "+z"  # a_camera: a z-up world
    assert read_splats(tmp_path / "b.glb")[0].meta["up"] == "+z"
    assert write_splats(tmp_path / "c.ply", r, up="-z") == "-z"  # said by the user: recorded
    assert read_splats(tmp_path / "c.ply")[0].meta["up"] == "-z"


def test_ply_layout_is_inria(tmp_path):
    from plyfile import PlyData

    s = random_splats(degree=1)
    write_splats(tmp_path / "a.ply", s)
    v = PlyData.read(str(tmp_path / "a.ply"))["vertex"]
    names = [p.name for p in v.properties]
    assert names == (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(9)]
                     + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert all(p.val_dtype in ("f4", "float32", "<f4") or str(p.val_dtype).endswith("f4") for p in v.properties)
    d = v.data
    np.testing.assert_allclose(1 / (1 + np.exp(-d["opacity"])), s.opacities_N, rtol=1e-6)
    np.testing.assert_allclose(np.exp(d["scale_1"]), s.scales_N3[:, 1], rtol=1e-6)
    np.testing.assert_array_equal(d["rot_0"], s.rotations_N4[:, 0])  # w first
    # f_rest is channel-major: the 3 red coefficients of degree 1, then the green ones, then blue
    np.testing.assert_array_equal(d["f_rest_1"], s.sh_NK3[:, 2, 0])
    np.testing.assert_array_equal(d["f_rest_3"], s.sh_NK3[:, 1, 1])
    write_splats(tmp_path / "b.ply", random_splats(degree=0))
    assert len(PlyData.read(str(tmp_path / "b.ply"))["vertex"].properties) == 17
    write_splats(tmp_path / "c.ply", random_splats(degree=0), full_sh=True)
    assert len(PlyData.read(str(tmp_path / "c.ply"))["vertex"].properties) == 62
    assert read_splats(tmp_path / "c.ply")[0].sh_degree == 0  # zero padding is not a real degree 3


def test_known_point_and_camera_land_where_expected(tmp_path):
    """Z-up engine world -> Y-up glTF/USD: (x, y, z) -> (x, z, -y); the camera's -Z (glTF/USD view axis)
    points where the OpenCV camera looked."""
    s = SplatSet.from_colors([[1.0, 2.0, 3.0]], [[1, 0, 0, 0]], [[0.1, 0.2, 0.3]], [0.5], [[1.0, 0.0, 0.0]])
    cam = a_camera()
    R = y_up_rotation("+z")
    np.testing.assert_array_equal(R @ [1, 2, 3], [1, 3, -2])
    write_splats(tmp_path / "a.glb", s, [cam], up="+z")
    j = gltf_json(tmp_path / "a.glb")
    import pygltflib

    g = pygltflib.GLTF2().load(str(tmp_path / "a.glb"))
    acc = g.accessors[g.meshes[0].primitives[0].attributes.POSITION]
    np.testing.assert_allclose(acc.min, [1, 3, -2])
    node = next(n for n in j["nodes"] if "camera" in n)
    M = np.array(node["matrix"]).reshape(4, 4).T  # glTF matrices are column-major
    np.testing.assert_allclose(M[:3, 3], [10, 1.7, 2])  # R @ (10, -2, 1.7)
    np.testing.assert_allclose(-M[:3, 2], R @ [1, 0, 0], atol=1e-12)  # looks along world +x
    np.testing.assert_allclose(M[:3, 1], R @ [0, 0, 1], atol=1e-12)  # its up is world up
    cam_json = j["cameras"][node["camera"]]["perspective"]
    assert cam_json["yfov"] == pytest.approx(2 * np.arctan(120 / (2 * 121.0)))

    from pxr import Usd, UsdGeom

    write_splats(tmp_path / "a.usda", s, [cam], up="+z")
    stage = Usd.Stage.Open(str(tmp_path / "a.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    prim = next(p for p in stage.Traverse() if p.GetTypeName() == "ParticleField3DGaussianSplat")
    np.testing.assert_allclose(np.array(prim.GetAttribute("positions").Get())[0], [1, 3, -2])
    cam_prim = next(p for p in stage.Traverse() if p.IsA(UsdGeom.Camera))
    W = np.array(UsdGeom.Xformable(cam_prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())).T
    np.testing.assert_allclose(W[:3, 3], [10, 1.7, 2], atol=1e-9)
    np.testing.assert_allclose(-W[:3, 2], R @ [1, 0, 0], atol=1e-9)
    gc = UsdGeom.Camera(cam_prim).GetCamera()
    assert gc.focalLength / gc.horizontalAperture == pytest.approx(120.0 / 160)


def test_sh_rotation_follows_the_world():
    """Colour seen along direction d in the old world == colour along R d in the rotated world."""
    s = random_splats(n=50, degree=3)
    R = y_up_rotation("-x") @ y_up_rotation("+z")
    t = s.transformed(R)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(sh.evaluate(t.sh_NK3.astype(np.float64), d @ R.T),
                               sh.evaluate(s.sh_NK3.astype(np.float64), d), atol=1e-5)


@pytest.mark.skipif(shutil.which("node") is None, reason="needs Node.js for Khronos' glTF-Validator")
@pytest.mark.parametrize("suffix", ["glb", "gltf"])
def test_gltf_validator_accepts(tmp_path, suffix):
    if not VALIDATOR.exists():
        pytest.fail(f"{VALIDATOR} missing: scripts/dev.sh test installs it (npm install --prefix .tools)")
    path = tmp_path / f"scene.{suffix}"
    write_splats(path, random_splats(degree=2), [a_camera()], up="+z")
    r = subprocess.run(["node", str(REPO / "scripts" / "gltf_validate.js"), str(path)], capture_output=True, text=True,
                       env={**os.environ, "NODE_PATH": str(VALIDATOR.parent)}, timeout=120)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    errors = [m for m in report["issues"]["messages"] if m["severity"] == 0]
    # The released validator does not know the extension's attribute semantics yet; nothing else may fail.
    assert {m["code"] for m in errors} <= {"MESH_PRIMITIVE_INVALID_ATTRIBUTE"}, errors
    assert all("KHR_gaussian_splatting:" in m["pointer"] for m in errors)
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    j = gltf_json(path)
    prim = j["meshes"][0]["primitives"][0]
    assert prim["mode"] == 0 and "KHR_gaussian_splatting" in j["extensionsUsed"]
    ext = prim["extensions"]["KHR_gaussian_splatting"]
    assert ext["kernel"] == "ellipse" and ext["colorSpace"] == "srgb_rec709_display"
    assert {"COLOR_0", "KHR_gaussian_splatting:SH_DEGREE_2_COEF_4"} <= set(prim["attributes"])
    assert report["info"]["totalVertexCount"] == 500 or report["info"].get("drawCallCount", 1) >= 1


@pytest.mark.parametrize("suffix", ["usda", "usdc", "usdz"])
def test_usd_validation_is_clean(tmp_path, suffix):
    path = tmp_path / f"scene.{suffix}"
    write_splats(path, random_splats(degree=1), [a_camera()], up="-y")
    assert validate_usd(path) == []


def test_splat_web_format_is_lossy_but_close(tmp_path):
    s = random_splats(degree=0)
    write_splats(tmp_path / "a.splat", s)
    r, _ = read_splats(tmp_path / "a.splat")
    assert (tmp_path / "a.splat").stat().st_size == 32 * len(s)
    order = np.lexsort(s.positions_N3.T)
    rorder = np.lexsort(r.positions_N3.T)
    np.testing.assert_array_equal(r.positions_N3[rorder], s.positions_N3[order])
    np.testing.assert_allclose(r.opacities_N[rorder], s.opacities_N[order], atol=1 / 255)
    dots = np.abs((r.rotations_N4[rorder] * s.rotations_N4[order]).sum(axis=1))
    assert dots.min() > 0.99


@pytest.mark.parametrize("bad, message", [
    (lambda s: s.positions_N3.__setitem__((3, 1), np.nan), "non-finite"),
    (lambda s: s.scales_N3.__setitem__((0, 0), -0.1), "negative"),
    (lambda s: s.opacities_N.__setitem__(2, 1.5), r"outside \[0, 1\]"),
    (lambda s: s.rotations_N4.__setitem__(4, 0.0), "zero quaternions"),
])
def test_bad_arrays_are_refused_and_nothing_is_lost(tmp_path, bad, message):
    target = tmp_path / "scene.glb"
    write_splats(target, random_splats(), up="+z")
    before = target.read_bytes()
    s = random_splats()
    bad(s)
    with pytest.raises(AssetError, match=message) as e:
        write_splats(target, s, up="+z")
    assert str(target) in str(e.value)
    assert target.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["scene.glb"]


def test_shape_problems_and_normalisation(caplog):
    s = random_splats(n=10)
    with pytest.raises(AssetError, match="no splats"):
        SplatSet(s.positions_N3[:0], s.rotations_N4[:0], s.scales_N3[:0], s.opacities_N[:0], s.sh_NK3[:0]).checked()
    with pytest.raises(AssetError, match="opacities has 9 rows"):
        SplatSet(s.positions_N3, s.rotations_N4, s.scales_N3, s.opacities_N[:9], s.sh_NK3).checked()
    with pytest.raises(AssetError, match="degree"):
        SplatSet(s.positions_N3, s.rotations_N4, s.scales_N3, s.opacities_N, np.zeros((10, 5, 3))).checked()
    with caplog.at_level(logging.WARNING):
        t = SplatSet(s.positions_N3, s.rotations_N4 * 3, s.scales_N3, s.opacities_N, s.sh_NK3).checked()
    assert "normalised" in caplog.text
    np.testing.assert_allclose(np.linalg.norm(t.rotations_N4, axis=1), 1, atol=1e-6)


def test_corrupt_files_give_clear_errors(tmp_path):
    for name, data in [("a.ply", b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n"),
                       ("b.glb", b"glTF\x02\x00\x00\x00garbage"), ("c.usda", b"#usda 1.0\n(\n"),
                       ("d.splat", b"\x00" * 33)]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(AssetError) as e:
            read_splats(tmp_path / name)
        assert name in str(e.value)


@pytest.mark.parametrize("suffix", [".ply", ".glb", ".gltf", ".usda", ".usdc", ".usdz", ".splat"])
def test_damaged_files_give_asset_errors_only(tmp_path, suffix):
    """A file cut short or with bytes overwritten (120 seeded damages each; 30 for USD, whose every read starts
    a child process) reads back or fails with an AssetError naming it, never another exception. Before this
    test a PLY ``element`` line without its count raised IndexError, a USDA file whose damaged bytes USD quotes
    raised UnicodeDecodeError from USD's own message, and a USDC file whose damaged array USD reads only on
    first use escaped as pxr's ErrorException."""
    good = tmp_path / f"good{suffix}"
    write_splats(good, random_splats(40, degree=1), [] if suffix == ".splat" else [a_camera()])
    data, bad = good.read_bytes(), tmp_path / f"bad{suffix}"
    for trial in range(30 if suffix.startswith(".usd") else 120):
        bad.write_bytes(damaged_bytes(data, trial))
        try:
            read_splats(bad)
        except AssetError as e:
            assert str(bad) in str(e)


def damaged_usdc(path: Path, trial: int) -> Path:
    """``path``: seeded damage ``trial`` of the suite's 6 KB .usdc (40 splats of SH degree 1 and a camera)."""
    good = path.with_name(f"good-{path.name}")
    write_splats(good, random_splats(40, degree=1), [a_camera()])
    path.write_bytes(damaged_bytes(good.read_bytes(), trial))
    good.unlink()
    return path


def test_usd_damage_that_crashes_or_floods_usd_core(tmp_path):
    """Two seeded damages of a 6 KB .usdc that usd-core 26.11 itself cannot take: trial 185 makes it crash
    (SIGSEGV), trial 119 makes it fill 16 GB over 30 s before it reports the file corrupt. Read in a child
    process under a memory ceiling (export.usd_process, export.memory_cap), both are AssetErrors within a second;
    the second says the ceiling was there. Should a later usd-core read trial 185, pick another crashing trial
    (scripts/damaged_inputs.py counts them) rather than drop the check."""
    crash, flood = damaged_usdc(tmp_path / "crash.usdc", 185), damaged_usdc(tmp_path / "flood.usdc", 119)
    with pytest.raises(AssetError, match=r"crash.usdc: USD crashed reading it \(SIGSEGV\)"):
        read_splats(crash)
    with pytest.raises(AssetError, match=r"flood.usdc: not a readable USD file \(Corrupt asset .*exception thrown "
                                         r"unpacking a value.*at most 2.0 GiB more memory: set MACE_READ_LIMIT_GB"):
        read_splats(flood)


def test_usd_crash_leaves_no_core_file(tmp_path, monkeypatch):
    """Where core files are allowed and written to the working directory (core_pattern a plain name), the
    child's crash on a damaged file still writes none into the user's folder."""
    resource = pytest.importorskip("resource")
    pattern = Path("/proc/sys/kernel/core_pattern")
    if not pattern.exists() or any(c in pattern.read_text() for c in "|/"):
        pytest.skip("this kernel does not write core files into the working directory")
    soft, hard = resource.getrlimit(resource.RLIMIT_CORE)
    if hard == 0:
        pytest.skip("core files are off for this process (hard RLIMIT_CORE 0)")
    work = tmp_path / "work"
    work.mkdir()
    damaged_usdc(work / "crash.usdc", 185)
    monkeypatch.chdir(work)
    resource.setrlimit(resource.RLIMIT_CORE, (hard, hard))
    try:
        with pytest.raises(AssetError, match="USD crashed reading it"):
            read_splats(Path("crash.usdc"))
    finally:
        resource.setrlimit(resource.RLIMIT_CORE, (soft, hard))
    assert sorted(p.name for p in work.iterdir()) == ["crash.usdc"]


def test_memory_cap_holds_only_inside_its_block():
    from export.memory_cap import GiB, address_space_cap

    with address_space_cap(GiB) as cap:
        assert cap == GiB
        with pytest.raises(MemoryError):
            np.empty(4 * GiB, dtype=np.uint8)  # address space alone: no page is touched
    np.empty(4 * GiB, dtype=np.uint8)
    with address_space_cap(None) as cap:
        assert cap is None


def test_memory_cap_setting(tmp_path, monkeypatch):
    from export.memory_cap import GiB, LIMIT_ENV, headroom_bytes

    f = tmp_path / "a.usdc"
    f.write_bytes(b"x" * 1000)
    assert headroom_bytes(f) == 2 * GiB  # at least 2 GiB; 64 x the file's size for large ones
    monkeypatch.setenv(LIMIT_ENV, "0.5")
    assert headroom_bytes(f) == GiB // 2
    monkeypatch.setenv(LIMIT_ENV, "0")
    assert headroom_bytes(f) is None
    monkeypatch.setenv(LIMIT_ENV, "lots")
    with pytest.raises(AssetError, match="a.usdc: MACE_READ_LIMIT_GB='lots' is not a number of GiB"):
        headroom_bytes(f)


def test_usd_read_in_a_child_keeps_warnings_and_the_path_given(tmp_path, caplog, monkeypatch):
    """The child's warnings are said again here, of the path as the caller gave it, not the child's absolute one."""
    from pxr import Gf, Usd, UsdVol

    monkeypatch.chdir(tmp_path)
    write_splats(Path("q.usda"), random_splats(20), [a_camera()])
    stage = Usd.Stage.Open("q.usda")  # orientations twice unit length, as another tool might write them
    splats = UsdVol.ParticleField3DGaussianSplat(next(p for p in stage.Traverse() if p.GetName() == "Splats"))
    q = splats.GetOrientationsAttr()
    q.Set([Gf.Quatf(2 * v.GetReal(), 2 * v.GetImaginary()) for v in q.Get()])
    stage.GetRootLayer().Save()
    with caplog.at_level(logging.WARNING):
        back, cams = read_splats(Path("q.usda"))
    assert "q.usda: 20 rotations were not unit quaternions; normalised" in caplog.text
    assert str(tmp_path) not in caplog.text
    np.testing.assert_allclose(np.linalg.norm(back.rotations_N4, axis=1), 1, atol=1e-6)
    assert len(cams) == 1 and cams[0].name == a_camera().name


@pytest.mark.parametrize("count", [41, 4_000_000_000])
def test_ply_vertex_count_past_the_end_of_the_file(tmp_path, count):
    """A vertex count the file's bytes cannot hold is an error before anything is allocated: 4e9 vertices made
    numpy try 253 GiB (MemoryError), and counts that fit in memory allocated it all to find the file short."""
    good = tmp_path / "good.ply"
    write_splats(good, random_splats(40))
    bad = tmp_path / "bad.ply"
    bad.write_bytes(good.read_bytes().replace(b"element vertex 40", f"element vertex {count}".encode()))
    with pytest.raises(AssetError, match=f"bad.ply: PLY is truncated: the header says {count} vertices of 68 bytes"):
        read_splats(bad)


@pytest.mark.parametrize("header, problem", [
    ("element vertex", "malformed PLY header line 'element vertex'"),
    ("element vertex -3", "malformed PLY header line 'element vertex -3'"),
    ("element vertex 2\nproperty float", "malformed PLY header line 'property float'"),
    ("element vertex 2\nproperty float x\nproperty float x", "unusable properties"),
    ("element vertex 2\nproperty float x y", "unsupported PLY property 'float x y'")])
def test_ply_header_lines_that_do_not_parse(tmp_path, header, problem):
    path = tmp_path / "h.ply"
    path.write_bytes(f"ply\nformat binary_little_endian 1.0\n{header}\nend_header\n".encode() + b"\0" * 64)
    with pytest.raises(AssetError, match=problem):
        read_splats(path)


def test_damaged_camera_files_give_asset_errors_only(tmp_path):
    """poses.json entries of the wrong type or value, and bytes that are not UTF-8, are AssetErrors naming the
    file (before: AttributeError, ValueError, OverflowError or UnicodeDecodeError)."""
    from export.cameras import read_poses_json

    good = a_camera().to_dict()
    cases = [[1], ["a.jpg"], [{**good, "inliers": "many"}], [{**good, "inliers": float("inf")}],
             [{**good, "width": None}], [{**good, "c2w": [[1, 2]]}], [{**good, "K": "f"}]]
    path = tmp_path / "poses.json"
    for rows in cases:
        path.write_text(json.dumps({"frames": rows}))
        with pytest.raises(AssetError) as e:
            read_poses_json(path)
        assert str(path) in str(e.value)
    path.write_bytes(b'{"frames": ["\xff\xfe"]}')
    with pytest.raises(AssetError, match="cannot read cameras"):
        read_poses_json(path)
    path.write_text(json.dumps({"frames": [good]}))
    assert read_poses_json(path)[0].inliers == 321


def test_cli_converts_with_cameras(tmp_path):
    s = random_splats(degree=0)
    write_splats(tmp_path / "in.ply", s, up="+z")
    poses = {"frames": [{**a_camera().to_dict()},
                        {"name": "lost.jpg", "K": a_camera().K_33.tolist(), "width": 160, "height": 120, "c2w": None,
                         "status": "not localized", "inliers": 3}]}
    (tmp_path / "poses.json").write_text(json.dumps(poses))

    def mace(*args):
        r = subprocess.run([sys.executable, "-m", "mace_engine", *args], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        return r.stdout

    assert "1 camera(s), up +z" in mace("export", str(tmp_path / "in.ply"), "-o", str(tmp_path / "a.usdz"),
                                        "--cameras", str(tmp_path / "poses.json"))
    mace("export", str(tmp_path / "a.usdz"), "-o", str(tmp_path / "b.glb"))  # cameras travel along
    mace("export", str(tmp_path / "b.glb"), "-o", str(tmp_path / "c.ply"))
    assert_same(s, read_splats(tmp_path / "c.ply")[0])
    info = json.loads(mace("info", str(tmp_path / "b.glb"), "--json"))
    assert info["count"] == 500 and info["sh_degree"] == 0 and info["cameras"] == 1 and info["up"] == "+z"
    np.testing.assert_allclose(info["bounds_min"], s.positions_N3.min(axis=0), rtol=1e-6)
    write_splats(tmp_path / "foreign.ply", s)  # no axis recorded, no cameras: -y, and the user is told
    said = mace("export", str(tmp_path / "foreign.ply"), "-o", str(tmp_path / "f.glb"))
    assert said.rstrip().endswith("up -y (assumed: no axis recorded and no cameras; give --up or --cameras)"), said


def test_usd_without_a_usable_pxr_says_what_to_install(tmp_path):
    """A Python without pxr (a ``pxr`` package that fails to import stands first on its path): writing and
    reading a USD file raise ImportError naming usd-core, the read's from its child process."""
    good = tmp_path / "good.usda"
    write_splats(good, random_splats(10), [a_camera()])
    (tmp_path / "nopxr" / "pxr").mkdir(parents=True)
    (tmp_path / "nopxr" / "pxr" / "__init__.py").write_text("raise ImportError('hidden by the test')\n")
    code = ("import sys\n"
            "from export.io import read_splats, write_splats\n"
            "for call in (lambda: read_splats(sys.argv[1]), lambda: write_splats(sys.argv[2], read_splats(sys.argv[3])[0])):\n"
            "    try:\n        call()\n    except ImportError as e:\n        print(type(e).__name__, e)\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "nopxr")}
    ply = tmp_path / "good.ply"
    write_splats(ply, random_splats(10))
    r = subprocess.run([sys.executable, "-c", code, str(good), str(tmp_path / "out.usdc"), str(ply)], cwd=REPO,
                       env=env, capture_output=True, text=True, timeout=120)
    lines = r.stdout.splitlines()
    assert len(lines) == 2, r.stdout + r.stderr
    for line in lines:
        assert line.startswith("ImportError USD files need usd-core's pxr module (>= 26.03)") and "hidden by the test" in line
    assert not (tmp_path / "out.usdc").exists()


def test_usd_read_falls_back_to_this_process_where_no_child_starts(tmp_path, monkeypatch, caplog):
    """An embedding whose sys.executable cannot be started (but whose own pxr works) still reads USD, here, and
    says that a damaged file could now crash it."""
    path = tmp_path / "a.usdc"
    write_splats(path, random_splats(10), [a_camera()])
    monkeypatch.setattr(sys, "executable", str(tmp_path / "no-such-python"))
    with caplog.at_level(logging.WARNING):
        s, cams = read_splats(path)
    assert len(s) == 10 and len(cams) == 1
    assert "a.usdc: read in this process, not a child, which a damaged file can crash" in caplog.text
