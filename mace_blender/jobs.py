"""The add-on's jobs as plain functions over files and records, so tests (and export_scene.py) run them
without Blender's event loop; operators only start them and poll."""
from __future__ import annotations

import json
import shutil
import subprocess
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
                   intrinsics: str | None = None, out: str | None = None, fallback: int = 0,
                   splat_head: str | None = None, polish_minutes: float = 0.0) -> tuple[EngineJob, str]:
    """``mace localize`` in the background; returns the job and the poses.json it will write (in a temporary
    folder unless ``out`` is given: call ``discard_output`` once it is read). ``fallback``: experts tried after
    the routed one on a photo it does not localize (``mace localize --fallback``). ``splat_head``: a Gaussian
    head (``mace splat``'s folder or gaussian_head.pt) that also turns each localized photo into splats
    (``photo_splats`` lists them). ``polish_minutes``: with a head, the photos' merged.ply is then optimised
    against the photos for that long (``mace localize --polish-minutes``; ``photo_polish`` reads the record);
    0 leaves it as merged."""
    if polish_minutes and not splat_head:
        raise ValueError("polishing the photos' merged splats needs a splat head")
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
    if splat_head:
        args += ["--splat-head", splat_head]
    if polish_minutes:
        args += ["--polish-minutes", repr(float(polish_minutes))]
    return EngineJob(python, args), out


def discard_output(poses_json: str) -> None:
    """Remove the temporary folder ``start_localize`` made for ``poses_json``; a path the caller chose stays."""
    folder = str(Path(poses_json).parent)
    if folder in _TEMP_DIRS:
        shutil.rmtree(folder, ignore_errors=True)
        _TEMP_DIRS.discard(folder)


def _poses_record(poses_json: str) -> dict:
    """poses.json as ``mace localize`` writes it (frames, up, merged splats, polish); {} for a bare list of
    cameras, which says none of that."""
    data = json.loads(Path(poses_json).read_text())
    return data if isinstance(data, dict) else {}


def read_localized(poses_json: str) -> tuple[list["cams_mod.CameraRecord"], dict[str, str], str | None]:
    """Records, {name: image path} and the map world's up axis as the poses.json says it (None: it does not)."""
    recs = cams_mod.read_poses_json(Path(poses_json))
    data = _poses_record(poses_json)
    images = {r["name"]: r["image"] for r in data.get("frames", []) if r.get("image")}
    return recs, images, data.get("up")


def photo_splats(poses_json: str) -> list[tuple[str, str]]:
    """(photo name, its splat file) for each photo ``mace localize --splat-head`` turned into splats; the
    files' paths in poses.json are relative to its folder."""
    base = Path(poses_json).parent
    return [(r["name"], str(base / r["splats"])) for r in _poses_record(poses_json).get("frames", []) if r.get("splats")]


def merged_photo_splats(poses_json: str) -> str | None:
    """The file holding every splatted photo's Gaussians with overlaps merged (``mace localize`` writes it
    beside them); None when poses.json names none (no photo splatted, or an engine from before it)."""
    rel = _poses_record(poses_json).get("merged_splats")
    return str(Path(poses_json).parent / rel) if rel else None


def photo_polish(poses_json: str) -> dict | None:
    """poses.json's record of polishing the photos' merged.ply (steps, seconds ``s``, ``psnr_before`` /
    ``psnr_after`` in dB at up to 4 of the photos); None when it was not polished."""
    rec = _poses_record(poses_json).get("polish")
    return rec if rec and rec.get("steps") else None


def polish_line(rec: dict) -> str:
    """The panel's short account of a ``photo_polish`` record."""
    return f"polished {rec['steps']} steps: {rec['psnr_before']:.1f} -> {rec['psnr_after']:.1f} dB"


def start_map_info(python: str, map_path: str, cameras: bool = False) -> EngineJob:
    """``mace info MAP --json`` in the background (``--cameras``: with the map's mapping cameras)."""
    return EngineJob(python, ["info", map_path, "--json", *(["--cameras"] if cameras else [])])


def map_info(job: EngineJob, state: str) -> dict:
    """The map summary a finished ``start_map_info`` job printed; RuntimeError with the engine's reason."""
    if state != "done":
        raise RuntimeError(job.error() if state == "failed" else f"reading the map {state}")
    info = next((e for e in job.events if "experts" in e), None)
    if info is None:
        raise RuntimeError("the engine printed no map summary")
    return info


def map_cameras(python: str, map_path: str,
                timeout: float = 120.0) -> tuple[list["cams_mod.CameraRecord"], str | None]:
    """The map's mapping cameras and its world's up axis (``mace info MAP --json --cameras``)."""
    job = start_map_info(python, map_path, cameras=True)
    try:
        state = job.wait(timeout)
    except subprocess.TimeoutExpired:
        job.cancel()
        raise RuntimeError(f"the engine did not read {map_path} within {timeout:.0f} s") from None
    info = map_info(job, state)
    recs = [cams_mod.camera_from_dict({**c, "status": "mapping", "inliers": 0}, map_path) for c in info["mapping_cameras_list"]]
    return recs, info.get("up")


def summary_lines(info: dict) -> list[str]:
    """The panel's few lines on a map (``mace info --json``): experts and gate, the mapping cameras' extent
    (x, y, z of the map's world frame, in the capture's unit) and the world's up axis, working resolution and
    encoder, landmarks."""
    n = info["experts"]
    x, y, z = info["camera_extent"]
    unit = info.get("unit")
    unit = "units" if unit in (None, "unknown") else unit  # COLMAP and instant-ngp captures have no metric scale
    lines = [f"{n} expert{'s' if n != 1 else ''}" + (" + gate" if info.get("gate") else "") + f", {info['file_mb']:.1f} MB",
             f"{info['mapping_cameras']} cameras over {x:.1f} x {y:.1f} x {z:.1f} {unit}"
             + (f", up {info['up']}" if info.get("up") else ""),  # not +z: the scene stands rotated in Blender
             f"short side {info['short_side']} px, encoder {_encoder_name(info['encoder']['spec'])}"]
    if info.get("landmarks"):
        lines.append(f"{info['landmarks']:,} landmarks for refinement")
    return lines


def _encoder_name(spec: str) -> str:
    """``xfeat``, or ``ace (ace_encoder_pretrained.pt)`` for ``ace:/a/long/path/...``: a sidebar line is short."""
    kind, _, path = spec.partition(":")
    return f"{kind} ({Path(path).name})" if path else kind
