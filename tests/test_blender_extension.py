"""The extension validates and builds with Blender's own tool, installs into bpy, registers, and its
engine check reports the engine's version or a clear error. Real bpy, in a subprocess with its own
BLENDER_USER_RESOURCES, under a timeout."""
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from mace_engine import __version__

REPO = Path(__file__).resolve().parents[1]


def blender_ext_tool() -> Path:
    try:
        import importlib.util
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("needs the bpy module (pip install bpy==5.0.1)")
    base = Path(list(spec.submodule_search_locations)[0])
    tools = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not tools:
        pytest.skip(f"Blender's extension tool not found under {base}")
    return tools[-1]


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory) -> Path:
    tool = blender_ext_tool()
    r = subprocess.run([sys.executable, str(tool), "validate", str(REPO)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr
    out = tmp_path_factory.mktemp("ext")
    r = subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(REPO), "--output-dir", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    (zip_path,) = out.glob("*.zip")
    return zip_path


def test_package_holds_only_the_addon(built_zip):
    names = set(zipfile.ZipFile(built_zip).namelist())
    assert {"blender_manifest.toml", "__init__.py", "mace_blender/__init__.py", "mace_blender/panel.py"} <= names
    assert not any(n.startswith(("tests/", "mace_engine/", "export/")) for n in names)


def test_installs_registers_and_checks_engine(built_zip, tmp_path):
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    r = subprocess.run(["timeout", "300", sys.executable, str(REPO / "tests" / "blender_install_check.py"),
                        str(built_zip), sys.executable], capture_output=True, text=True, env=env, cwd=tmp_path)
    line = next((l for l in r.stdout.splitlines() if l.startswith("@@RESULT ")), None)
    assert line, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(line[len("@@RESULT "):])
    assert res["enabled"] and res["panel"]
    assert res["check_ok"] and res["status_ok"] == f"mace {__version__}"
    assert not res["check_bad"] and res["status_bad"] == "engine not found at /no/such/python"
    assert "engine not found at /no/such/python" in res["error_reported"]
    assert not res["panel_after_disable"]
