"""ACE / DSAC* layout: ``train|test/{rgb,poses,calibration}[/depth]/``.

Frame names are ``split/file`` (files may repeat across splits). Files pair by the part of the file name before the first dot (``0000.jpg`` / ``0000.txt``, or 7-Scenes'
``frame-000000.color.png`` / ``frame-000000.pose.txt``). Poses: 4x4 camera-to-world, OpenCV axes.
Calibration: a 3x3 K (OpenCV pixel convention) or a single focal length, principal point at the image
centre ((w - 1) / 2, (h - 1) / 2 in OpenCV's convention). Optional ``depth/KEY.npy``: planar z, float32.
"""
from __future__ import annotations

import json

from pathlib import Path

import numpy as np

from export.cameras import PHOTO_SUFFIXES
from export.conventions import UP_AXES, centred_intrinsics
from mace_engine.data.capture import SPLITS, Capture, Frame
from mace_engine.data.images import image_size
from mace_engine.data.options import ReadOptions
from mace_engine.data.readers.textfiles import read_matrix, write_matrix
from mace_engine.errors import DatasetError

IMAGE_SUFFIXES = set(PHOTO_SUFFIXES)  # the list the add-on uses too (export/cameras.py)
FORMAT = "ace"


def looks_like(root: Path) -> bool:
    return any((root / s / "rgb").is_dir() for s in SPLITS)


def _key(path: Path) -> str:
    return path.name.split(".")[0]


def _files_by_key(folder: Path, suffixes: set[str] | None) -> dict[str, Path]:
    if not folder.is_dir():
        raise DatasetError(folder, "folder is missing")
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or not p.is_file():
            continue
        if suffixes is not None and p.suffix.lower() not in suffixes:
            continue
        if _key(p) in out:
            raise DatasetError(p, f"two files share the key {_key(p)!r} (also {out[_key(p)].name})")
        out[_key(p)] = p
    return out


def _intrinsics(path: Path, width: int, height: int) -> np.ndarray:
    values = read_matrix(path)
    if values.size == 1:
        f = float(values[0])
        return centred_intrinsics(f, width, height)
    if values.size == 9:
        return values.reshape(3, 3)
    raise DatasetError(path, f"calibration must be one focal length or a 3x3 K, found {values.size} numbers")


def read(root: Path, options: ReadOptions = ReadOptions()) -> Capture:
    frames: list[Frame] = []
    for split in SPLITS:
        base = root / split
        if not base.is_dir():
            continue
        rgb = _files_by_key(base / "rgb", IMAGE_SUFFIXES)
        poses = _files_by_key(base / "poses", {".txt"})
        calib = _files_by_key(base / "calibration", {".txt"})
        depth = _files_by_key(base / "depth", {".npy"}) if (base / "depth").is_dir() else {}
        for name, other in (("poses", poses), ("calibration", calib)):
            for key in sorted(set(rgb) ^ set(other)):
                lone = rgb.get(key) or other.get(key)
                missing = name if key in rgb else "rgb"
                raise DatasetError(lone, f"unpaired file: no matching file in {split}/{missing}/")
        for key, image_path in rgb.items():
            w, h = image_size(image_path)
            frames.append(Frame(
                name=f"{split}/{image_path.name}", split=split, image_path=image_path, width=w, height=h,
                K_33=_intrinsics(calib[key], w, h), c2w_44=read_matrix(poses[key], (4, 4)),
                depth_path=depth.get(key)))
    if not frames:
        raise DatasetError(root, "no images found under train/rgb or test/rgb")
    return Capture(root=root, format=FORMAT, frames=frames, unit="m", up=_recorded_up(root))


def _recorded_up(root: Path) -> str | None:
    """The up axis a generator recorded beside the data (the synthetic towns' ``scene.json``), if any."""
    spec = root / "scene.json"
    if not spec.is_file():
        return None
    try:
        spec_data = json.loads(spec.read_text())
    except (OSError, ValueError):  # not our generator's file (ValueError: not UTF-8, or not JSON)
        return None
    up = spec_data.get("up") if isinstance(spec_data, dict) else None
    return up if up in UP_AXES else None


def write(capture: Capture, root: Path, link_images: bool = True) -> None:
    """Write ``capture`` in the ACE layout (3x3 K files). Images are symlinked (or copied)."""
    import shutil

    for f in capture.frames:
        key = Path(f.name).name.split(".")[0]
        base = root / f.split
        for sub in ("rgb", "poses", "calibration"):
            (base / sub).mkdir(parents=True, exist_ok=True)
        target = base / "rgb" / (key + f.image_path.suffix)
        if link_images:
            target.symlink_to(f.image_path.absolute())
        else:
            shutil.copyfile(f.image_path, target)
        write_matrix(base / "poses" / f"{key}.txt", f.c2w_44)
        write_matrix(base / "calibration" / f"{key}.txt", f.K_33)
