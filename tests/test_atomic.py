"""Atomic outputs (export/atomic.py): a failed write leaves the previous output and no temporary sibling; a
finished one has the permissions a plain open() / mkdir would give it, not mkstemp's private 0o600."""
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from export.atomic import atomic_dir, atomic_file, atomic_path
from export.io import write_splats
from export.splats import SplatSet

posix_only = pytest.mark.skipif(os.name != "posix", reason="POSIX permission bits")


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _only(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_failed_write_leaves_the_previous_output(tmp_path):
    f, d, p = tmp_path / "map.mace", tmp_path / "splats", tmp_path / "scene.usdc"
    f.write_text("old map")
    d.mkdir()
    (d / "merged.ply").write_text("old splats")
    p.write_text("old usd")
    for ctx, fill in ((atomic_file(f, "w"), lambda h: h.write("half a new map")),
                      (atomic_dir(d), lambda t: (t / "merged.ply").write_text("half")),
                      (atomic_path(p), lambda t: t.write_text("half"))):
        with pytest.raises(KeyboardInterrupt):
            with ctx as handle:
                fill(handle)
                raise KeyboardInterrupt  # Ctrl-C in the middle of the write
    assert f.read_text() == "old map" and (d / "merged.ply").read_text() == "old splats" and p.read_text() == "old usd"
    assert _only(tmp_path) == ["map.mace", "scene.usdc", "splats"]  # no .tmp- sibling left
    with atomic_file(f, "w") as h:
        h.write("new map")
    assert f.read_text() == "new map" and _only(tmp_path) == ["map.mace", "scene.usdc", "splats"]


@posix_only
def test_new_outputs_get_the_umask_not_private_modes(tmp_path, umask_027):
    with atomic_file(tmp_path / "a.json", "w") as h:
        h.write("{}")
    with atomic_dir(tmp_path / "splats") as t:
        (t / "merged.ply").write_text("x")
    with atomic_path(tmp_path / "scene.usdc") as t:
        t.write_text("x")
    assert _mode(tmp_path / "a.json") == 0o640 and _mode(tmp_path / "scene.usdc") == 0o640  # 0o666 & ~0o027
    assert _mode(tmp_path / "splats") == 0o750  # 0o777 & ~0o027: the team can enter it, others cannot


@posix_only
def test_a_replaced_output_keeps_its_mode(tmp_path, umask_027):
    for name, mode in (("shared.glb", 0o664), ("private.mace", 0o600)):
        path = tmp_path / name
        path.write_text("old")
        os.chmod(path, mode)
        with atomic_file(path, "w") as h:
            h.write("new")
        assert path.read_text() == "new" and _mode(path) == mode, name
    d = tmp_path / "site"
    d.mkdir()
    os.chmod(d, 0o755)
    with atomic_dir(d) as t:
        (t / "index.html").write_text("x")
    assert _mode(d) == 0o755


@posix_only
@pytest.mark.parametrize("suffix", ["ply", "glb", "usdz", "splat"])
def test_assets_are_readable_like_any_file(tmp_path, suffix):
    """What `mace export` and the add-on write, through the real writers (USD's own file handling included)."""
    if suffix == "usdz":
        pytest.importorskip("pxr")
    old = os.umask(0o022)
    try:
        rng = np.random.default_rng(0)
        q = rng.normal(size=(50, 4))
        s = SplatSet(rng.normal(size=(50, 3)), q / np.linalg.norm(q, axis=1, keepdims=True),
                     rng.uniform(0.01, 0.1, (50, 3)), rng.uniform(0.1, 0.9, 50), rng.normal(size=(50, 1, 3)), {})
        write_splats(tmp_path / f"scene.{suffix}", s)
    finally:
        os.umask(old)
    assert _mode(tmp_path / f"scene.{suffix}") == 0o644
    assert _only(tmp_path) == [f"scene.{suffix}"]
