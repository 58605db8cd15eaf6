"""instant-ngp / nerfstudio ``transforms.json`` (also NeRF-synthetic ``transforms_{train,test}.json``).

``transform_matrix``: camera-to-world in OpenGL camera axes (x right, y up, looking down -z), turned into
OpenCV axes on reading. Intrinsics ``fl_x fl_y cx cy`` (or ``camera_angle_x``) with COLMAP's pixel
convention (top-left pixel centre at (0.5, 0.5)), distortion ``k1 k2 [k3] p1 p2``; any of them may be
overridden per frame. ``file_path`` is relative to the file and may not leave the dataset root; a
path without extension gets ``.png`` / ``.jpg`` as found. One file: split by ``ReadOptions``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from export.conventions import COLMAP_PIXEL_OFFSET, c2w_opencv_to_opengl, c2w_opengl_to_opencv
from mace_engine.data.capture import Capture, Distortion, Frame
from mace_engine.data.images import image_size
from mace_engine.data.options import ReadOptions
from mace_engine.data.paths import resolve_inside
from mace_engine.data.readers.textfiles import read_text
from mace_engine.errors import DatasetError

FORMAT = "transforms"
SINGLE = "transforms.json"
PER_SPLIT = {"train": "transforms_train.json", "test": "transforms_test.json"}
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y",
                  "k1", "k2", "k3", "p1", "p2", "camera_model")
UNSUPPORTED_MODELS = ("OPENCV_FISHEYE", "EQUIRECTANGULAR", "FISHEYE")


def looks_like(root: Path) -> bool:
    return (root / SINGLE).is_file() or (root / PER_SPLIT["train"]).is_file()


def _load_json(path: Path) -> dict:
    try:
        data = json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise DatasetError(path, f"not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise DatasetError(path, "no 'frames' list")
    if not all(isinstance(fr, dict) for fr in data["frames"]):
        raise DatasetError(path, "an entry of 'frames' is not an object")
    return data


def _image_path(root: Path, file_path: str, source: Path) -> Path:
    path = resolve_inside(root, file_path, source)
    if path.suffix == "" and not path.is_file():
        for ext in (".png", ".jpg", ".jpeg"):
            if path.with_suffix(ext).is_file():
                return path.with_suffix(ext)
    return path


def _frame(root: Path, source: Path, meta: dict, fr: dict, split: str) -> Frame:
    cam = {k: fr.get(k, meta.get(k)) for k in INTRINSIC_KEYS}
    if "file_path" not in fr or "transform_matrix" not in fr:
        raise DatasetError(source, f"a frame lacks 'file_path' or 'transform_matrix': {str(fr)[:80]}")
    name = str(fr["file_path"])
    if str(cam["camera_model"] or "OPENCV").upper() in UNSUPPORTED_MODELS:
        raise DatasetError(source, f"frame {name}: camera_model {cam['camera_model']} is not supported")
    image_path = _image_path(root, name, source)
    try:
        w, h, K, dist = _intrinsics(cam, image_path, name, source)
    except (TypeError, ValueError, OverflowError) as e:  # a string, a list or NaN where a number goes
        raise DatasetError(source, f"frame {name}: an intrinsic is not a usable number ({e})") from None
    try:
        c2w_gl = np.array(fr["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(source, f"frame {name}: transform_matrix is not numeric") from None
    if c2w_gl.shape == (3, 4):
        c2w_gl = np.vstack([c2w_gl, [0, 0, 0, 1]])
    if c2w_gl.shape != (4, 4):
        raise DatasetError(source, f"frame {name}: transform_matrix has shape {c2w_gl.shape}, not 4x4")
    return Frame(name=name, split=split, image_path=image_path, width=w, height=h, K_33=K,
                 c2w_44=c2w_opengl_to_opencv(c2w_gl), distortion=dist)


def _intrinsics(cam: dict, image_path: Path, name: str, source: Path):
    """``(w, h, K_33 in OpenCV's pixel convention, distortion)`` of a frame's merged intrinsic keys."""
    if cam["w"] is None or cam["h"] is None:
        w, h = image_size(image_path)
    else:
        w, h = int(cam["w"]), int(cam["h"])
    fx = cam["fl_x"]
    if fx is None and cam["camera_angle_x"] is not None:
        fx = 0.5 * w / math.tan(0.5 * float(cam["camera_angle_x"]))
    fy = cam["fl_y"]
    if fy is None and cam["camera_angle_y"] is not None:
        fy = 0.5 * h / math.tan(0.5 * float(cam["camera_angle_y"]))
    if fx is None and fy is None:
        raise DatasetError(source, f"frame {name}: no focal length (fl_x/fl_y or camera_angle_x)")
    fx = float(fx if fx is not None else fy)
    fy = float(fy if fy is not None else fx)
    cx = float(cam["cx"]) if cam["cx"] is not None else w / 2
    cy = float(cam["cy"]) if cam["cy"] is not None else h / 2
    K = np.array([[fx, 0, cx - COLMAP_PIXEL_OFFSET], [0, fy, cy - COLMAP_PIXEL_OFFSET], [0, 0, 1]])
    return w, h, K, Distortion(**{k: float(cam[k] or 0.0) for k in ("k1", "k2", "p1", "p2", "k3")})


def read(root: Path, options: ReadOptions = ReadOptions()) -> Capture:
    frames = []
    if (root / SINGLE).is_file():
        source = root / SINGLE
        meta = _load_json(source)
        entries = sorted(meta["frames"], key=lambda fr: str(fr.get("file_path", "")))
        for i, fr in enumerate(entries):
            frames.append(_frame(root, source, meta, fr, options.split_of(i)))
    else:
        for split, fname in PER_SPLIT.items():
            source = root / fname
            if source.is_file():
                meta = _load_json(source)
                frames += [_frame(root, source, meta, fr, split) for fr in meta["frames"]]
    if not options.undistort:
        frames = [Frame(**{**f.__dict__, "distortion": Distortion()}) for f in frames]
    if not frames:
        raise DatasetError(root, "transforms file lists no frames")
    return Capture(root=root, format=FORMAT, frames=frames, unit="unknown")


def write(capture: Capture, path: Path) -> None:
    """One ``transforms.json`` with per-frame intrinsics (the split is not stored in this format)."""
    frames = []
    for f in capture.frames:
        K = f.K_33
        frames.append({
            "file_path": Path(f.image_path).relative_to(path.parent).as_posix() if f.image_path.is_relative_to(path.parent)
            else f.name,
            "transform_matrix": c2w_opencv_to_opengl(f.c2w_44).tolist(),
            "fl_x": K[0, 0], "fl_y": K[1, 1],
            "cx": K[0, 2] + COLMAP_PIXEL_OFFSET, "cy": K[1, 2] + COLMAP_PIXEL_OFFSET,
            "w": f.width, "h": f.height,
            "k1": f.distortion.k1, "k2": f.distortion.k2, "k3": f.distortion.k3,
            "p1": f.distortion.p1, "p2": f.distortion.p2,
        })
    path.write_text(json.dumps({"camera_model": "OPENCV", "frames": frames}, indent=1))
