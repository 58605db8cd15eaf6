"""The extension validates and builds with Blender's own tool, installs into bpy, registers, and its
engine check reports the engine's version or a clear error. Real bpy, in a subprocess with its own
BLENDER_USER_RESOURCES, under a timeout."""
import json
import os
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mace_engine import __version__

REPO = Path(__file__).resolve().parents[1]


# The two Blenders the extension is tested on: bpy 5.0.1 in the engine's own environment (Python 3.11), and
# bpy 5.3.1 (Python 3.13, numpy 2, native Gaussian splats) in its own, set up by scripts/dev.sh test.
BLENDER53_PYTHON = os.environ.get("MACE_BLENDER53_PYTHON") or str(REPO / ".venv-blender53" / "bin" / "python")


@pytest.fixture(scope="module", params=["5.0.1", "5.3.1"])
def blender(request) -> dict:
    """{"version", "python"} of a Python with that bpy, or a loud skip when this machine lacks it."""
    python = sys.executable if request.param == "5.0.1" else BLENDER53_PYTHON
    probe = ("import importlib.util, json, importlib.metadata as m; s = importlib.util.find_spec('bpy'); "
             "print(json.dumps([m.version('bpy'), list(s.submodule_search_locations)]))")
    try:
        r = subprocess.run([python, "-c", probe], capture_output=True, text=True, timeout=60)
    except OSError:
        r = None
    if r is None or r.returncode != 0:
        msg = (f"bpy {request.param} NOT TESTED: no Python with it at {python} (scripts/dev.sh test builds "
               f"{REPO / '.venv-blender53'} from Python 3.13; set MACE_BLENDER53_PYTHON)")
        warnings.warn(msg)
        pytest.skip(msg)
    version, (base,) = json.loads(r.stdout)
    assert version == request.param, f"{python} has bpy {version}, expected {request.param}"
    tools = sorted(Path(base).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not tools:
        pytest.skip(f"Blender's extension tool not found under {base}")
    return {"version": version, "python": python, "tool": tools[-1]}


def _at_least(blender: dict, *version: int) -> bool:
    return tuple(int(v) for v in blender["version"].split(".")) >= version


@pytest.fixture(scope="module")
def built_zip(blender, tmp_path_factory) -> Path:
    """Validated and built by that Blender's own extension tool, run by its own Python."""
    tool, py = str(blender["tool"]), blender["python"]
    r = subprocess.run([py, tool, "validate", str(REPO)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr
    out = tmp_path_factory.mktemp("ext")
    r = subprocess.run([py, tool, "build", "--source-dir", str(REPO), "--output-dir", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    (zip_path,) = out.glob("*.zip")
    return zip_path


def test_package_holds_only_the_addon(built_zip):
    names = set(zipfile.ZipFile(built_zip).namelist())
    assert {"blender_manifest.toml", "__init__.py", "mace_blender/__init__.py", "mace_blender/panel.py",
            "export/io.py", "export/ply.py"} <= names
    assert not any(n.startswith(("tests/", "mace_engine/", "scripts/", "docs/")) for n in names)
    # every module the add-on's files import is in the package
    py = {n for n in names if n.endswith(".py")}
    assert {f"mace_blender/{p.name}" for p in (REPO / "mace_blender").glob("*.py")} <= py
    assert {f"export/{p.name}" for p in (REPO / "export").glob("*.py")} <= py


def test_installs_registers_and_checks_engine(blender, built_zip, tmp_path):
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    r = subprocess.run(["timeout", "300", blender["python"], str(REPO / "tests" / "blender_install_check.py"),
                        str(built_zip), sys.executable], capture_output=True, text=True, env=env, cwd=tmp_path)
    line = next((l for l in r.stdout.splitlines() if l.startswith("@@RESULT ")), None)
    assert line, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(line[len("@@RESULT "):])
    assert res["enabled"] and res["panel"]
    assert res["check_ok"] and res["status_ok"] == f"mace {__version__}"
    assert not res["check_bad"] and res["status_bad"] == "engine not found at /no/such/python"
    assert "engine not found at /no/such/python" in res["error_reported"]
    assert not res["panel_after_disable"]
    props, missing = res["panel_props"]  # what the sidebar draws is registered
    assert {"map_path", "splat_head", "photo_splats", "polish_minutes"} <= set(props) and not missing, res["panel_props"]
    n_ops, missing, bogus = res["panel_ops"]
    assert n_ops >= 6 and not missing and not bogus, res["panel_ops"]
    globs = set(res["photo_glob"].split(";"))
    assert {"*.jpg", "*.JPEG", "*.png", "*.tif", "*.TIFF", "*.webp", "*.bmp"} <= globs, res["photo_glob"]


def test_addon_reads_the_photos_the_engine_reads(tmp_path):
    """The add-on may not import the engine; its photo types come from export/, and must be the engine's."""
    from mace_blender.jobs import PHOTO_SUFFIXES, photos_in
    from mace_engine.data.readers.ace import IMAGE_SUFFIXES

    assert set(PHOTO_SUFFIXES) == IMAGE_SUFFIXES
    for name in ("b.WEBP", "a.tif", "c.jpeg", "notes.txt", "d.png.json"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "e.jpg").mkdir()  # a folder is not a photo
    assert [Path(p).name for p in photos_in(tmp_path)] == ["a.tif", "b.WEBP", "c.jpeg"]


def test_map_summary_lines_from_the_engines_json(tiny_map):
    """The panel's lines come from `mace info --json`: the add-on's reading of the engine's summary."""
    from mace_blender.jobs import summary_lines
    from mace_engine.cli.info import map_summary

    info = json.loads(json.dumps(map_summary(tiny_map)))  # what the engine prints
    lines = summary_lines(info)
    x, y, z = info["camera_extent"]
    assert lines[0] == f"1 expert, {info['file_mb']:.1f} MB"
    assert lines[1] == f"{info['mapping_cameras']} cameras over {x:.1f} x {y:.1f} x {z:.1f} m, up +z"
    assert lines[2] == "short side 120 px, encoder xfeat"
    assert len(lines) == 3 + bool(info["landmarks"])
    many = summary_lines({**info, "experts": 4, "gate": True, "unit": "unknown", "landmarks": 119822,
                          "encoder": {"spec": "ace:/weights/of/ace/ace_encoder_pretrained.pt", "channels": 512}})
    assert many[0].startswith("4 experts + gate, ") and many[1].endswith(" units, up +z")
    assert many[2].endswith("encoder ace (ace_encoder_pretrained.pt)") and many[3] == "119,822 landmarks for refinement"
    assert summary_lines({**info, "up": None})[1].endswith(" m")  # an engine from before the up axis


def test_a_map_from_before_the_up_axis_has_its_cameras_say_it(tiny_map, tmp_path):
    from mace_engine.cli.info import map_summary
    from mace_engine.model.mapfile import load_map, save_map

    m = load_map(tiny_map)
    assert m.scene.pop("up") == "+z"  # the tiny town's scene.json states it, and the map keeps it
    save_map(m, tmp_path / "old.mace")
    assert map_summary(tmp_path / "old.mace")["up"] == "+z"  # its upright mapping cameras imply it


def _scene_inputs(work: Path, tiny_scene: Path) -> None:
    """known.ply, poses.json (one localized camera with an off-centre principal point, one rejected),
    point.json (a world point in front of the camera), photos/ (four tiny test frames)."""
    import shutil

    import numpy as np

    from export.cameras import CameraRecord
    from export.io import write_splats
    from export.splats import SplatSet

    rng = np.random.default_rng(0)
    n = 5000
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    write_splats(work / "known.ply", SplatSet(rng.normal(size=(n, 3)), q, rng.uniform(0.01, 0.2, (n, 3)),
                                              rng.uniform(0.05, 0.95, n), rng.normal(size=(n, 4, 3)) * 0.3, {"up": "+z"}))
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2] = [0, -1, 0], [0, 0, -1], [1, 0, 0]  # looking along +x, z up
    c2w[:3, 3] = [2.0, 1.0, 1.6]
    K = np.array([[114.3, 0, 84.2], [0, 114.3, 55.1], [0, 0, 1]])
    photos = work / "photos"
    photos.mkdir()
    test_rgb = sorted((tiny_scene / "test" / "rgb").iterdir())[:4]
    for p in test_rgb:
        shutil.copy(p, photos / p.name)
    good = CameraRecord("q_good.png", K, 160, 120, c2w, inliers=123, expert=1).to_dict()
    good["image"] = str(photos / test_rgb[0].name)
    bad = CameraRecord("q_bad.png", K, 160, 120, None, status="not localized", inliers=4).to_dict()
    (work / "poses.json").write_text(json.dumps({"frames": [good, bad]}))
    (work / "point.json").write_text(json.dumps({"X": [9.0, 0.3, 2.4]}))


def test_scene_operators_with_real_files(blender, built_zip, tiny_map, tiny_scene, tiny_splat_head, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    _scene_inputs(work, tiny_scene)
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    r = subprocess.run(["timeout", "600", blender["python"], str(REPO / "tests" / "blender_scene_check.py"), str(built_zip),
                        sys.executable, str(tiny_map), str(work), str(tiny_splat_head)], capture_output=True, text=True,
                       env=env, cwd=tmp_path)
    line = next((l for l in r.stdout.splitlines() if l.startswith("@@RESULT ")), None)
    assert line, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(line[len("@@RESULT "):])
    assert res["splat_count"] == 5000 and res["splat_max_diff"] == 0.0  # attributes intact, exactly
    # Blender 5.3+: a native GAUSSIAN_SPLAT point cloud; older: the mesh + Geometry Nodes display
    assert res["splat_data"] == (["POINTCLOUD", "GAUSSIAN_SPLAT"] if _at_least(blender, 5, 3) else ["MESH", None])
    assert res["pose_max_diff"] < 1e-5  # matrix_world == c2w (OpenCV) converted to Blender camera axes
    assert res["pixel_diff"] < 1e-3, res  # Blender's camera projects the point where the engine does
    assert res["rejected"] == ["q_bad.png"] and res["background"]
    assert res["custom_props"] == {"mace_status": "localized", "mace_inliers": 123, "mace_expert": 1}
    for fmt in ("glb", "usdz", "ply"):
        assert res[f"export_{fmt}_diff"] < 1e-5, (fmt, res)
    assert res["export_glb_cameras"] == 1 and res["export_usdz_cameras"] == 1
    assert res["localize_state"] == "done" and res["queried"] == 4 and res["localize_ticks"] > 0
    assert res["localize_progress"] == 1.0
    # the job ran with --fallback 1 (an option the engine did not know would fail it above)
    assert set(res["experts_run"]) <= {1, 2}
    # the head turned each localized photo into 160 x 120 Gaussians, one object each under the MACE World
    assert len(res["photo_splats"]) == res["localized"] >= 2, res["photo_splats"]
    assert all(n == 160 * 120 and parent == "MACE World" for _, n, parent in res["photo_splats"]), res["photo_splats"]
    assert res["export_with_photo_splats"] == 5000 + 160 * 120 * res["localized"]
    # Merged (the default): one object, the photos' overlaps merged, as the engine wrote merged.ply
    [(name, photos, n_merged, parent)] = res["photo_splats_merged"]
    assert name == "Photo splats (merged)" and parent == "MACE World" and res["photo_splats_default"] == "MERGED"
    assert photos == ", ".join(p for p, _, _ in res["photo_splats"]), photos
    assert res["merged_file_gaussians"] == ["merged.ply", n_merged, n_merged] and n_merged < 160 * 120 * res["localized"]
    assert res["export_with_merged_splats"] == 5000 + n_merged
    assert res["polish_default"] == [0.0, None]  # Polish is opt-in; polishing is checked headless below
    assert res["polish_without_head"] == "polishing the photos' merged splats needs a splat head"
    assert res["photo_splats_failure"] == [True, 0, True], res["photo_splats_failure"]  # the scene as it was
    assert res["cancel_state"] == "cancelled" and res["cancel_returncode"] != 0
    assert not res["cancel_left_output"] and res["collections_unchanged"]
    assert res["temp_output_removed"] and res["chosen_output_kept"]  # no mace-localize-* folder left in /tmp
    assert res["mapping_cameras"] > 0 and res["render_written"]
    # the Map field's summary, read in the background: experts, extent, working resolution
    at_once, lines, error, timer_done = res["summary_good"]
    assert at_once == "reading the map..." and not error and timer_done
    assert lines[0].startswith("1 expert, ") and lines[1].endswith(" m, up +z") and "short side 120 px" in lines[2], lines
    assert res["summary_restored"] == lines
    assert res["summary_missing"][:3] == [f"no file at {work / 'no_such.mace'}", [f"no file at {work / 'no_such.mace'}"], True]
    at_once, lines, error, _ = res["summary_bad"]
    assert error and len(lines) == 1 and lines[0].startswith("map not read: ") and "bad.mace" in lines[0], lines
    assert res["summary_switch"] == [True, True, True]
    assert (work / "scene_workbench.png").stat().st_size > 1000
    assert res["localized_up"] == "+z"  # mace localize says the map world's up axis
    # a y-down capture stands upright in Blender under the MACE World; its exports stay in its own world
    assert res["upright_world"] == ["MACE World", "-y", True, True, "-y"], res["upright_world"]
    assert res["upright_pose_diff"] < 1e-5 and res["upright_camera_up_z"] > 0.99
    assert res["upright_splat_diff"] < 1e-5
    for key in ("upright_export", "upright_export_moved", "upright_off_export"):
        assert max(res[key]) < 1e-4, (key, res[key])  # splats, camera pose, PLY up axis and unit
    assert res["upright_moved_pose_diff"] > 1.0  # moving the empty did move the capture in Blender
    late = res["upright_late_cameras"]  # imported after a script moved the empty: placed by where it is now
    assert len(late) == 2 and max(late) < 1e-4, late
    off = res["upright_off"]
    assert off[:3] == [True, True, True] and off[3] < 1e-5, off  # Upright off: engine world = Blender's
    on = res["upright_on_again"]
    assert on[:2] == ["-y", True] and on[2] < 1e-5, on
    # a .blend from before Upright: as it was until the next import, which adopts its objects upright
    assert res["old_blend_opened"] == [True, True, True], res["old_blend_opened"]
    assert max(res["old_blend_export"]) < 1e-4, res["old_blend_export"]
    assert res["old_blend_adopted"] == ["-y", True, 3, True], res["old_blend_adopted"]
    assert max(res["old_blend_upright"]) < 1e-5, res["old_blend_upright"]
    assert max(res["old_blend_export_adopted"]) < 1e-4, res["old_blend_export_adopted"]


def test_export_scene_headless(blender, tiny_map, tiny_scene, tiny_splat_head, tmp_path):
    work = tmp_path / "in"
    work.mkdir()
    _scene_inputs(work, tiny_scene)
    from PIL import Image

    # photos as a pipeline gets them: not only PNG (lossless, so the poses are the PNGs' own)
    pngs = sorted((work / "photos").iterdir())
    for src, dst in zip(pngs[:2], ("q1.webp", "q2.TIF")):
        with Image.open(src) as im:
            im.save(work / "photos" / dst, lossless=True) if dst.endswith("webp") else im.save(work / "photos" / dst)
        src.unlink()
    out = tmp_path / "out"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user"), "MACE_ENGINE_PYTHON": sys.executable}
    cmd = ["timeout", "600", blender["python"], str(REPO / "export_scene.py"), "--map", str(tiny_map), "--images",
           str(work / "photos"), "--focal", "114.3", "--splats", str(work / "known.ply"), "--out", str(out),
           "--formats", "ply,glb,usdz", "--blend", str(out / "scene.blend"), "--splat-head", str(tiny_splat_head),
           "--polish-minutes", "0.1"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "photos localized" in r.stdout and "5000 Gaussians" in r.stdout
    from export.io import read_splats

    poses = json.loads((out / "poses.json").read_text())["frames"]
    assert sorted(Path(f["image"]).name for f in poses) == sorted(p.name for p in (work / "photos").iterdir())
    n_loc = sum(f["localized"] for f in poses)
    assert f"{n_loc} photos splatted (merged)" in r.stdout and all(("splats" in f) == f["localized"] for f in poses)
    n_merged = json.loads((out / "poses.json").read_text())["merged_gaussians"]
    assert 160 * 120 <= n_merged < 160 * 120 * n_loc
    # --polish-minutes: merged.ply fitted to the photos (poses.json's record), and the printout says so
    polish = json.loads((out / "poses.json").read_text())["polish"]
    assert polish["minutes"] == 0.1 and polish["steps"] >= 3 and polish["psnr_after"] > polish["psnr_before"], polish
    assert f"polished {polish['steps']} steps: {polish['psnr_before']:.1f} -> {polish['psnr_after']:.1f} dB" in r.stdout
    for fmt in ("ply", "glb", "usdz"):  # the known splats and the localized photos' merged splats
        s, cams = read_splats(out / f"scene.{fmt}")
        assert len(s) == 5000 + n_merged and (fmt == "ply" or len(cams) == n_loc)
    assert (out / "scene.blend").stat().st_size > 10_000
    # the .blend: the capture under its MACE World, and nothing of Blender's startup scene (cube, light, camera)
    probe = ("import bpy, json, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); print('@@' + json.dumps("
             "[[o.name, o.type, o.parent and o.parent.name] for o in bpy.data.objects]))")
    r = subprocess.run([blender["python"], "-c", probe, str(out / "scene.blend")], capture_output=True, text=True,
                       env=env, timeout=300)
    objs = json.loads(next(l for l in r.stdout.splitlines() if l.startswith("@@"))[2:])
    assert ["MACE World", "EMPTY", None] in objs and ["known", "POINTCLOUD" if _at_least(blender, 5, 3) else "MESH",
                                                       "MACE World"] in objs, objs
    cams = [o for o in objs if o[1] == "CAMERA"]
    assert len(cams) == n_loc and all(o[2] == "MACE World" for o in cams), objs
    assert ["Photo splats (merged)", "POINTCLOUD" if _at_least(blender, 5, 3) else "MESH", "MACE World"] in objs
    assert len(objs) == n_loc + 3, objs
    # neither --focal nor --intrinsics: each photo's EXIF; these have none, and the engine's error comes through
    bad = subprocess.run([blender["python"], str(REPO / "export_scene.py"), "--map", str(tiny_map), "--images",
                          str(work / "photos"), "--out", str(tmp_path / "x")], capture_output=True, text=True,
                         env=env, timeout=300)
    assert bad.returncode == 1 and "no focal length in its EXIF" in bad.stderr, bad.stderr[-2000:]
    bad = subprocess.run([blender["python"], str(REPO / "export_scene.py"), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 1 and bad.stderr.strip() == "export_scene: error: nothing to export: give --splats (or --splat-head)"
    for extra in ([], ["--photo-splats", "each"]):  # nothing to polish: refused before the engine starts
        bad = subprocess.run([blender["python"], str(REPO / "export_scene.py"), "--map", str(tiny_map), "--images",
                              str(work / "photos"), "--focal", "114.3", "--out", str(tmp_path / "refused"),
                              "--polish-minutes", "1", *extra, *(["--splat-head", str(tiny_splat_head)] if extra else [])],
                             capture_output=True, text=True, env=env, timeout=300)
        assert bad.returncode == 1 and "--polish-minutes polishes the photos' merged splats" in bad.stderr, bad.stderr
        assert not (tmp_path / "refused").exists()  # refused before anything is written
    # `blender -b -P export_scene.py -- ARGS` hands the script Blender's own argv: only what follows `--` counts
    bad = subprocess.run([blender["python"], str(REPO / "export_scene.py"), "-b", "--", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 1 and bad.stderr.strip() == "export_scene: error: nothing to export: give --splats (or --splat-head)"


def test_native_splats_render_in_cycles(blender, built_zip, tmp_path):
    """Blender 5.3+: the imported GAUSSIAN_SPLAT point cloud renders in Cycles where the splats are, in
    their colour (a red splat left of centre, a green one right, on black), through the MACE World empty
    that stands their y-down world upright."""
    if not _at_least(blender, 5, 3):
        pytest.skip(f"bpy {blender['version']} has no native Gaussian splats (the mesh display is tested above)")
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    r = subprocess.run(["timeout", "300", blender["python"], str(REPO / "tests" / "blender_splat_render_check.py"),
                        str(built_zip), str(tmp_path)], capture_output=True, text=True, env=env, cwd=tmp_path)
    line = next((l for l in r.stdout.splitlines() if l.startswith("@@RESULT ")), None)
    assert line, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(line[len("@@RESULT "):])
    left, right, corner = (np.array(res[k]) for k in ("left", "right", "corner"))
    assert left[0] > 0.3 and left[0] > 3 * left[1], res  # red
    assert right[1] > 0.3 and right[1] > 3 * right[0], res  # green
    assert corner.max() < 0.05, res  # nothing where there is no splat
    assert res["parent"] == "-y"  # they were given in a y-down world, rendered through the MACE World
