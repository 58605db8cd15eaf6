"""The dependency rules of the layout: mace_engine never imports bpy; export never imports torch or bpy;
mace_blender never imports torch. Checked on the source (every import statement) and at run time."""
import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# The synthetic-scene render script runs in its own Blender process, never inside the engine.
BPY_SUBPROCESS_SCRIPTS = {REPO / "mace_engine" / "synth" / "render_blender.py"}


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


def check(package: str, forbidden: set[str], exempt=frozenset()):
    bad = []
    for path in sorted((REPO / package).rglob("*.py")):
        if path in exempt:
            continue
        hit = imported_roots(path) & forbidden
        if hit:
            bad.append(f"{path.relative_to(REPO)} imports {sorted(hit)}")
    assert not bad, bad


def test_engine_never_imports_bpy():
    check("mace_engine", {"bpy", "mathutils", "bpy_extras", "mace_blender"}, BPY_SUBPROCESS_SCRIPTS)


def test_export_is_numpy_only():
    check("export", {"torch", "bpy", "mace_engine", "mace_blender", "cv2"})


def test_blender_addon_never_imports_torch():
    check("mace_blender", {"torch", "mace_engine"})


def test_running_the_cli_loads_no_bpy():
    code = ("import sys, mace_engine.cli.main as m, mace_engine.synth.generate, mace_engine.data;"
            "assert 'bpy' not in sys.modules, 'bpy loaded'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_no_render_or_cache_is_committed():
    """The top-level folders are the layout's; a rendered scene or a cache (``MACE_CACHE`` pointed inside the
    checkout, as ``MACE_CACHE=1`` once did) must not land in git. Checked on a git checkout only."""
    r = subprocess.run(["git", "-C", str(REPO), "ls-files"], capture_output=True, text=True)
    if r.returncode != 0:
        import pytest

        pytest.skip("not a git checkout")
    tops = {p.split("/")[0] for p in r.stdout.splitlines() if "/" in p}
    assert tops <= {".ci", "docs", "export", "mace_blender", "mace_engine", "scripts", "tests"}, sorted(tops)
    renders = [p for p in r.stdout.splitlines() if "/synth/" in p and "-seed" in p]
    assert not renders, renders[:5]
