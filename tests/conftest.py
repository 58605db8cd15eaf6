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
def tiny_scene(tmp_path_factory) -> Path:
    """The synthetic `tiny` scene, rendered once per session (or reused from MACE_CACHE)."""
    from mace_engine.synth.generate import SynthConfig, default_out, generate

    out = default_out("tiny", 0) if os.environ.get("MACE_CACHE") else tmp_path_factory.mktemp("synth") / "tiny"
    return generate(SynthConfig(preset="tiny", seed=0, out=out))
