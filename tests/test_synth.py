"""The synthetic town: deterministic spec, real Blender render, camera conventions verified numerically."""
import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from export.conventions import backproject_depth, project_points
from mace_engine.data import load_capture
from mace_engine.errors import MaceError
from mace_engine.synth.generate import SynthConfig, generate
from mace_engine.synth.presets import PRESETS
from mace_engine.synth.spec import build_spec


def test_spec_is_deterministic_and_seeded():
    assert build_spec(PRESETS["tiny"], 3) == build_spec(PRESETS["tiny"], 3)
    assert build_spec(PRESETS["default"], 0) != build_spec(PRESETS["default"], 1)


def test_default_spec_is_a_large_town_walked_densely():
    spec = build_spec(PRESETS["default"], 0)
    assert min(spec["extent_m"]) >= 100
    assert len({d["style"] for d in spec["districts"]}) == 4  # 2 x 2 districts, all different
    assert len(spec["buildings"]) > 100 and len(spec["lamps"]) > 20
    train = [f for f in spec["frames"] if f["split"] == "train"]
    test = [f for f in spec["frames"] if f["split"] == "test"]
    assert 200 <= len(train) and 50 <= len(test) and (spec["width"], spec["height"]) == (320, 240)
    # The 200 m route passes three of the four districts: each of those has mapping cameras within 10 m
    # of one of its blocks (the fourth is scenery).
    cams = _map_cams_xy(spec)
    walked = 0
    for d in spec["districts"]:
        near = False
        for b in d["blocks"]:
            x0, y0, x1, y1 = b["rect"]
            dx = np.maximum(0, np.maximum(x0 - cams[:, 0], cams[:, 0] - x1))
            dy = np.maximum(0, np.maximum(y0 - cams[:, 1], cams[:, 1] - y1))
            near |= bool((np.hypot(dx, dy) < 10).any())
        walked += near
    assert walked >= 3
    # Video-like mapping: consecutive frames of a pass are well under a metre apart (ACE needs the overlap).
    half = cams[: len(cams) // 2]
    assert np.median(np.linalg.norm(np.diff(half, axis=0), axis=1)) < 0.7
    # Queries walk an offset path: none sits exactly on a mapping camera.
    qs = np.array([np.array(f["c2w"])[:3, 3] for f in test])
    d = np.linalg.norm(qs[:, None, :2] - cams[None], axis=2).min(axis=1)
    assert d.min() > 0.5 and np.median(d) < 4.0


def _map_cams_xy(spec: dict) -> np.ndarray:
    """(F, 2) ground-plane positions (m) of the mapping cameras, first pass then second."""
    return np.array([np.array(f["c2w"])[:2, 3] for f in spec["frames"] if f["split"] == "train"])


def _first_pass_steps_m(spec: dict) -> np.ndarray:
    """(F/2 - 1,) lengths (m) of the consecutive camera steps of the route's first pass."""
    cams = _map_cams_xy(spec)
    return np.linalg.norm(np.diff(cams[: len(cams) // 2], axis=0), axis=1)


def test_large_spec_walks_a_longer_route_as_densely_as_default():
    default, large = build_spec(PRESETS["default"], 0), build_spec(PRESETS["large"], 0)
    assert len({d["style"] for d in large["districts"]}) == 6  # 3 x 2 districts, every style once
    assert 1.7 < _first_pass_steps_m(large).sum() / _first_pass_steps_m(default).sum() < 1.9  # 360 m vs 200 m
    for spec in (default, large):  # the same spacing, so only the scene's size differs
        assert 0.55 < np.median(_first_pass_steps_m(spec)) < 0.65


def test_denoise_prefilter_is_in_the_spec_only_where_it_is_not_the_default(tiny_scene):
    """The tiny scene renders with OIDN's FAST prefilter (the suite's time); the towns keep Cycles' ACCURATE
    default and a spec without the key, so their earlier renders (and the results made on them) still match."""
    assert "denoise_prefilter" not in build_spec(PRESETS["default"], 0)
    assert "denoise_prefilter" not in build_spec(PRESETS["large"], 0)
    assert build_spec(PRESETS["tiny"], 0)["denoise_prefilter"] == "FAST"
    assert json.loads((tiny_scene / "checks.json").read_text())["denoise_prefilter"] == "FAST"  # what Blender used


def test_tiny_scene_renders_in_ace_layout(tiny_scene):
    cap = load_capture(tiny_scene)
    spec = json.loads((tiny_scene / "scene.json").read_text())
    assert cap.format == "ace" and cap.unit == "m"
    assert len(cap.split("train")) == PRESETS["tiny"].n_map and len(cap.split("test")) == PRESETS["tiny"].n_query
    f = cap.split("train")[0]
    img = np.asarray(Image.open(f.image_path))
    assert img.shape == (120, 160, 3) and img.std() > 10  # a real picture, not a blank frame
    assert f.depth_path is not None and np.load(f.depth_path).shape == (120, 160)
    want = {fr["name"]: fr for fr in spec["frames"]}
    for fr in cap.frames:
        src = want[fr.name.split("/")[1].rsplit(".", 1)[0]]
        assert np.allclose(fr.c2w_44, src["c2w"], atol=1e-9) and np.allclose(fr.K_33, src["K"])


def test_camera_conventions_match_blender(tiny_scene):
    """Blender's own projection of ray-cast hits equals ours (K, c2w in OpenCV conventions), and the
    rendered depth back-projected with K and pose lands on the geometry Blender's ray cast hits."""
    spec = json.loads((tiny_scene / "scene.json").read_text())
    checks = json.loads((tiny_scene / "checks.json").read_text())
    frames = {fr["name"]: fr for fr in spec["frames"]}
    W, H = spec["width"], spec["height"]
    n = 0
    for ch in checks["frames"]:
        fr = frames[ch["name"]]
        K, c2w = np.array(fr["K"]), np.array(fr["c2w"])
        depth = np.load(tiny_scene / fr["split"] / "depth" / f"{fr['name']}.npy")
        pix = np.array([s["pixel"] for s in ch["samples"]])
        hits = np.array([s["hit"] for s in ch["samples"]])
        view = np.array([s["blender_view"] for s in ch["samples"]])
        uv, z = project_points(K, c2w, hits)
        assert np.abs(uv - pix).max() < 1e-3
        # Blender's normalised view coordinates: x right from the left edge, y up from the bottom edge.
        uv_blender = np.stack([view[:, 0] * W - 0.5, (1 - view[:, 1]) * H - 0.5], axis=1)
        assert np.abs(uv_blender - uv).max() < 1e-3
        assert np.abs(view[:, 2] - z).max() < 1e-4  # Blender's view z is our planar depth
        d = depth[pix[:, 1].astype(int), pix[:, 0].astype(int)]
        P = backproject_depth(K, c2w, pix, d)
        err = np.linalg.norm(P - hits, axis=1) / z
        assert np.median(err) < 1e-3 and np.mean(err < 1e-2) > 0.9
        n += len(pix)
    assert n >= 100


def test_renderer_failure_keeps_previous_output(tmp_path, tiny_scene):
    """A failed render leaves the previous output intact and no temporary folder; an unfinished render of
    another spec beside it is discarded, not resumed."""
    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("previous run")
    stale = tmp_path / ".scene.partial"
    (stale / "train" / "depth").mkdir(parents=True)
    (stale / "scene.json").write_text(json.dumps({"another": "spec"}))
    np.save(stale / "train" / "depth" / "f.npy", np.zeros((2, 2), np.float32))
    with pytest.raises(MaceError, match="renderer"):
        generate(SynthConfig(preset="tiny", out=out, python=sys.executable, blender="/bin/false"))
    assert (out / "keep.txt").read_text() == "previous run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_cli_synth_reuses_complete_output(tiny_scene):
    t = subprocess.run([sys.executable, "-m", "mace_engine", "--progress", "json", "synth", "--preset", "tiny",
                        "-o", str(tiny_scene)], capture_output=True, text=True, timeout=120)
    assert t.returncode == 0, t.stderr
    assert "already rendered" in t.stderr and f"train    {PRESETS['tiny'].n_map} frames" in t.stdout


def test_terminated_render_keeps_its_frames_and_no_renderer(tmp_path):
    """SIGTERM mid-render (a Cancel button, a timeout): no output and no renderer left, the frames rendered
    so far kept in the hidden partial folder for the same command to resume."""
    import signal
    import time

    from mace_engine.synth.generate import partial_dir, rendered_frames

    out = tmp_path / "scene"
    cmd = [sys.executable, "-m", "mace_engine", "--progress", "json", "synth", "--preset", "tiny", "-o", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stdout:  # wait until the renderer is actually rendering frames
        if '"done": 2' in line:
            break
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=60) == 130
    time.sleep(1)
    assert [q.name for q in tmp_path.iterdir()] == [".scene.partial"] and not out.exists()
    ps = subprocess.run(["pgrep", "-f", f"render_blender.py -- .*{tmp_path.name}"], capture_output=True, text=True)
    assert ps.stdout.strip() == ""
    assert 2 <= len(rendered_frames(partial_dir(out))) < PRESETS["tiny"].n_map + PRESETS["tiny"].n_query


def test_interrupted_render_resumes_where_it_stopped(tmp_path, tiny_scene):
    """Eight of the tiny scene's frames (a spec of its own, so the test renders 8 frames, not 176),
    interrupted after two: rendering the same spec again renders only the others, leaves the kept ones
    alone, and gives the frames of an uninterrupted render (``tiny_scene``)."""
    import signal
    import time

    from mace_engine.synth.generate import SynthConfig, is_complete, partial_dir, render_resumable, rendered_frames

    full = build_spec(PRESETS["tiny"], 0)
    spec = {**full, "frames": full["frames"][::22]}
    out = tmp_path / "scene"
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    # The default SIGINT handler, as in a terminal: a job started in the background (`cmd &`) inherits
    # SIGINT ignored, and Python then installs no KeyboardInterrupt handler (the render ran to the end).
    code = ("import json, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from pathlib import Path; from mace_engine.synth.generate import SynthConfig, "
            "render_resumable; render_resumable(json.loads(Path(sys.argv[1]).read_text()), Path(sys.argv[2]), "
            "SynthConfig())")
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "spec.json"), str(out)])
    deadline = time.time() + 600
    while len(rendered_frames(partial_dir(out))) < 2 and p.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)  # KeyboardInterrupt: the engine kills its renderer
    p.wait(timeout=60)
    assert not out.exists()
    kept = {q: q.stat().st_mtime_ns for q in rendered_frames(partial_dir(out))}
    assert 2 <= len(kept) < len(spec["frames"])

    render_resumable(spec, out, SynthConfig(), extra_files={"region.json": '{"cluster": 0}'})
    assert is_complete(out, spec) and not partial_dir(out).exists()
    assert json.loads((out / "region.json").read_text()) == {"cluster": 0}  # moved in with the frames
    log_lines = (out / "render.log").read_text().splitlines()
    first = json.loads(next(l for l in log_lines if l.startswith("@@MACE "))[len("@@MACE "):])
    assert first["done"] == len(kept)  # the renderer started from the kept frames
    for q, mtime in kept.items():  # ... and left them alone
        assert (out / q.relative_to(partial_dir(out))).stat().st_mtime_ns == mtime
    for fr in spec["frames"]:  # kept and resumed frames alike
        name = f"{fr['split']}/rgb/{fr['name']}.png"
        im_a = np.asarray(Image.open(out / name), dtype=np.float32)
        im_b = np.asarray(Image.open(tiny_scene / name), dtype=np.float32)
        assert np.abs(im_a - im_b).mean() < 1.0, name
