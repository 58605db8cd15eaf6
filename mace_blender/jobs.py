"""The add-on's jobs as plain functions over files and records, so tests (and export_scene.py) run them
without Blender's event loop; operators only start them and poll."""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from .assets import cameras as cams_mod
from .engine import EngineJob

_TEMP_DIRS: set[str] = set()  # folders start_localize made for its poses.json; discard_output removes them

PHOTO_SUFFIXES = cams_mod.PHOTO_SUFFIXES  # the photo types `mace localize` reads (one list, in export/cameras.py)


def photo_glob() -> str:
    """A file browser filter for PHOTO_SUFFIXES in both cases (``*.jpg;*.JPG;...``)."""
    return ";".join(f"*{s};*{s.upper()}" for s in PHOTO_SUFFIXES)


def photos_in(folder: str | Path) -> list[str]:
    """The photos directly in ``folder`` (PHOTO_SUFFIXES, any case), sorted by path."""
    return sorted(str(p) for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES)


def start_localize(python: str, map_path: str, images: list[str], focal: float | None = None,
                   intrinsics: str | None = None, out: str | None = None, fallback: int = 0) -> tuple[EngineJob, str]:
    """``mace localize`` in the background; returns the job and the poses.json it will write (in a temporary
    folder unless ``out`` is given: call ``discard_output`` once it is read). ``fallback``: experts tried after
    the routed one on a photo it does not localize (``mace localize --fallback``)."""
    if out is None:
        folder = tempfile.mkdtemp(prefix="mace-localize-")
        _TEMP_DIRS.add(folder)
        out = str(Path(folder) / "poses.json")
    args = ["localize", map_path, *images, "-o", out]
    if intrinsics:
        args += ["--intrinsics", intrinsics]
    elif focal:
        args += ["--focal", str(focal)]  # neither: the engine reads each photo's EXIF focal length
    if fallback:
        args += ["--fallback", str(int(fallback))]
    return EngineJob(python, args), out


def discard_output(poses_json: str) -> None:
    """Remove the temporary folder ``start_localize`` made for ``poses_json``; a path the caller chose stays."""
    folder = str(Path(poses_json).parent)
    if folder in _TEMP_DIRS:
        shutil.rmtree(folder, ignore_errors=True)
        _TEMP_DIRS.discard(folder)


def read_localized(poses_json: str) -> tuple[list["cams_mod.CameraRecord"], dict[str, str]]:
    """Records and {name: image path} from a poses.json."""
    recs = cams_mod.read_poses_json(Path(poses_json))
    data = json.loads(Path(poses_json).read_text())
    images = {r["name"]: r["image"] for r in data.get("frames", []) if r.get("image")}
    return recs, images


def map_cameras(python: str, map_path: str, timeout: float = 120.0) -> list["cams_mod.CameraRecord"]:
    """The map's mapping cameras (``mace info MAP --json --cameras``)."""
    job = EngineJob(python, ["info", map_path, "--json", "--cameras"])
    state = job.wait(timeout)
    if state != "done":
        raise RuntimeError(job.error())
    info = next(e for e in job.events if "mapping_cameras_list" in e)
    return [cams_mod.camera_from_dict({**c, "status": "mapping", "inliers": 0}, map_path) for c in info["mapping_cameras_list"]]
