from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip: users' clones have no ../shared."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the project's shared real captures; absent in a plain clone)")
    return path


@pytest.fixture(scope="session")
def native_built() -> None:
    """The compiled renderer (``render.native``), built here once a session. Without a C++ compiler a user's
    clone skips what needs it (the rest renders in torch); CI has one, so there it must build."""
    from mace_engine.render import native

    if not native.available():
        if os.environ.get("CI"):
            pytest.fail(f"the compiled renderer did not build on CI: {native.why_not()}")
        pytest.skip(f"the compiled renderer is not built here ({native.why_not()}); torch renders instead")


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """The synthetic `tiny` scene, rendered once per session (or reused from MACE_CACHE)."""
    from mace_engine.synth.generate import SynthConfig, default_out, generate

    out = default_out("tiny", 0) if os.environ.get("MACE_CACHE") else tmp_path_factory.mktemp("synth") / "tiny"
    return generate(SynthConfig(preset="tiny", seed=0, out=out))


@pytest.fixture(scope="session")
def tiny_map(tiny_scene, tmp_path_factory) -> Path:
    """A small real map of the tiny scene, trained once per session through the CLI."""
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("maps") / "tiny.mace"
    r = subprocess.run([sys.executable, "-m", "mace_engine", "--progress", "none", "map", str(tiny_scene), "-o", str(out),
                        "--iterations", "700", "--buffer", "150000", "--short-side", "120", "--width", "256"],
                       capture_output=True, text=True, timeout=3600)
    # Width 256, not the default 512: a quarter of the head's multiply-adds, 5 min instead of 17 on 2 AVX2
    # cores (float32), and on this scene within the accuracy test's bounds by 1.9x over 3 seeds, if somewhat
    # worse than 512 (docs/results/LOG.md, "Head width"); it also loads a non-default width. 700 iterations, not
    # 1000: 219 -> 155-176 s, the queries over 3 seeds 81-88 % localized, 79-85 cm / 4.4-5.1 deg, within the
    # accuracy test's bounds by 1.6x or more (docs/results/LOG.md, "A faster test suite").
    assert r.returncode == 0, r.stderr[-2000:]
    return out


@pytest.fixture(scope="session")
def tiny_splat_head(tiny_map, tiny_scene, tmp_path_factory) -> Path:
    """``mace splat``'s output folder (with its gaussian_head.pt) for the tiny map, trained 15 s through the CLI
    and its merged.ply polished 15 s, on the scene without the generator's scene.json, as a user's capture comes
    (no recorded up axis)."""
    import subprocess
    import sys

    capture = tmp_path_factory.mktemp("capture")
    for split in ("train", "test"):
        (capture / split).symlink_to(tiny_scene / split, target_is_directory=True)
    out = tmp_path_factory.mktemp("splat") / "splats"
    r = subprocess.run([sys.executable, "-m", "mace_engine", "--progress", "none", "splat", str(tiny_map), str(capture),
                        "-o", str(out), "--minutes", "0.25", "--views", "6", "--eval-views", "2",
                        "--polish-minutes", "0.25"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out
