"""COLMAP sparse models, text and binary (``cameras``, ``images``; ``points3D`` is not needed).

COLMAP stores world-to-camera poses (qvec w-first, tvec) in OpenCV camera axes, and puts the centre
of the top-left pixel at (0.5, 0.5): principal points shift by -0.5 on reading, +0.5 on writing.
Models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV (images undistorted on load).
Layout: ``ROOT/images/`` plus the model in ``ROOT/sparse/0/``, ``ROOT/sparse/`` or ``ROOT/``.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from export.conventions import COLMAP_PIXEL_OFFSET, invert_rigid, matrix_to_quat_wxyz, quat_wxyz_to_matrix, rigid_from_Rt
from mace_engine.data.capture import Capture, Distortion, Frame
from mace_engine.data.options import ReadOptions
from mace_engine.data.paths import resolve_inside
from mace_engine.data.readers.textfiles import read_text
from mace_engine.errors import DatasetError

FORMAT = "colmap"
# model name -> (COLMAP model id, number of params)
MODELS = {"SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "SIMPLE_RADIAL": (2, 4), "RADIAL": (3, 5),
          "OPENCV": (4, 8), "OPENCV_FISHEYE": (5, 8), "FULL_OPENCV": (6, 12), "FOV": (7, 5),
          "SIMPLE_RADIAL_FISHEYE": (8, 4), "RADIAL_FISHEYE": (9, 5), "THIN_PRISM_FISHEYE": (10, 12)}
MODEL_BY_ID = {i: (name, n) for name, (i, n) in MODELS.items()}
SUPPORTED = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


@dataclass(frozen=True)
class ColmapCamera:
    model: str
    width: int
    height: int
    params: tuple[float, ...]


def model_dir(root: Path) -> Path | None:
    for d in (root / "sparse" / "0", root / "sparse", root):
        if (d / "cameras.bin").is_file() or (d / "cameras.txt").is_file():
            return d
    return None


def looks_like(root: Path) -> bool:
    return model_dir(root) is not None


# ---------------------------------------------------------------- intrinsics conversion

def camera_to_K(cam: ColmapCamera, source: Path) -> tuple[np.ndarray, Distortion]:
    """COLMAP camera -> (K_33 in OpenCV pixel convention, distortion)."""
    if cam.model not in SUPPORTED:
        raise DatasetError(source, f"camera model {cam.model} is not supported (use one of {', '.join(SUPPORTED)}; "
                                   "COLMAP's image_undistorter turns others into PINHOLE)")
    p = cam.params
    if cam.model == "PINHOLE" or cam.model == "OPENCV":
        fx, fy, cx, cy = p[:4]
    else:
        fx = fy = p[0]
        cx, cy = p[1:3]
    dist = Distortion()
    if cam.model == "SIMPLE_RADIAL":
        dist = Distortion(k1=p[3])
    elif cam.model == "RADIAL":
        dist = Distortion(k1=p[3], k2=p[4])
    elif cam.model == "OPENCV":
        dist = Distortion(k1=p[4], k2=p[5], p1=p[6], p2=p[7])
    K = np.array([[fx, 0, cx - COLMAP_PIXEL_OFFSET], [0, fy, cy - COLMAP_PIXEL_OFFSET], [0, 0, 1]], dtype=np.float64)
    return K, dist


def K_to_camera(K_33: np.ndarray, width: int, height: int, dist: Distortion) -> ColmapCamera:
    if np.abs(K_33[0, 1]) > 1e-12:
        raise ValueError("COLMAP cameras cannot express a skewed K")
    fx, fy = K_33[0, 0], K_33[1, 1]
    cx, cy = K_33[0, 2] + COLMAP_PIXEL_OFFSET, K_33[1, 2] + COLMAP_PIXEL_OFFSET
    if dist.is_zero:
        return ColmapCamera("PINHOLE", width, height, (fx, fy, cx, cy))
    if dist.k3 != 0:
        raise ValueError("COLMAP's OPENCV model has no k3")
    return ColmapCamera("OPENCV", width, height, (fx, fy, cx, cy, dist.k1, dist.k2, dist.p1, dist.p2))


# ---------------------------------------------------------------- text

def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cams = {}
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        e = line.split()
        try:
            model = e[1]
            n = MODELS[model][1]
            cams[int(e[0])] = ColmapCamera(model, int(e[2]), int(e[3]), tuple(float(v) for v in e[4:4 + n]))
            if len(e) != 4 + n:
                raise ValueError(f"{model} takes {n} parameters, line has {len(e) - 4}")
        except (IndexError, KeyError, ValueError) as err:
            raise DatasetError(path, f"line {lineno}: bad camera ({err})") from None
    return cams


def _read_images_txt(path: Path) -> list[tuple[int, np.ndarray, np.ndarray, int, str]]:
    """(image_id, qvec_wxyz, tvec, camera_id, name) per image; the POINTS2D line after each is skipped."""
    out = []
    lines = read_text(path).splitlines()
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line or line.startswith("#"):
            continue
        e = line.split(maxsplit=9)
        try:
            out.append((int(e[0]), np.array(e[1:5], dtype=np.float64), np.array(e[5:8], dtype=np.float64),
                        int(e[8]), e[9]))
        except (IndexError, ValueError) as err:
            raise DatasetError(path, f"line {i}: bad image line ({err})") from None
        i += 1  # POINTS2D line (possibly empty)
    return out


# ---------------------------------------------------------------- binary

def _unpack(fid: BinaryIO, fmt: str, path: Path):
    size = struct.calcsize("<" + fmt)
    data = fid.read(size)
    if len(data) != size:
        raise DatasetError(path, "file is truncated")
    return struct.unpack("<" + fmt, data)


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    cams = {}
    with open(path, "rb") as fid:
        (n,) = _unpack(fid, "Q", path)
        for _ in range(n):
            cam_id, model_id, w, h = _unpack(fid, "iiQQ", path)
            if model_id not in MODEL_BY_ID:
                raise DatasetError(path, f"unknown camera model id {model_id}")
            model, n_params = MODEL_BY_ID[model_id]
            cams[cam_id] = ColmapCamera(model, int(w), int(h), _unpack(fid, "d" * n_params, path))
    return cams


def _read_images_bin(path: Path) -> list[tuple[int, np.ndarray, np.ndarray, int, str]]:
    out = []
    with open(path, "rb") as fid:
        size = os.fstat(fid.fileno()).st_size
        (n,) = _unpack(fid, "Q", path)
        for _ in range(n):
            image_id, qw, qx, qy, qz, tx, ty, tz, cam_id = _unpack(fid, "idddddddi", path)
            name = bytearray()
            while (c := fid.read(1)) != b"\x00":
                if not c:
                    raise DatasetError(path, "file is truncated")
                name += c
            (n_pts,) = _unpack(fid, "Q", path)
            try:
                text = name.decode("utf-8")
            except UnicodeDecodeError:
                raise DatasetError(path, f"image {image_id}: its name is not UTF-8 ({bytes(name[:40])!r})") from None
            if 24 * n_pts > size - fid.tell():
                raise DatasetError(path, f"file is truncated (image {text!r}: {n_pts} 2D points past its end)")
            fid.seek(24 * n_pts, 1)  # x, y (double) + point3D_id (int64) per 2D point
            out.append((image_id, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cam_id, text))
    return out


# ---------------------------------------------------------------- capture

def read(root: Path, options: ReadOptions = ReadOptions()) -> Capture:
    mdir = model_dir(root)
    if mdir is None:
        raise DatasetError(root, "no COLMAP model (cameras.bin/.txt) in sparse/0, sparse or the root")
    binary = (mdir / "cameras.bin").is_file()
    cam_path = mdir / ("cameras.bin" if binary else "cameras.txt")
    img_path = mdir / ("images.bin" if binary else "images.txt")
    if not img_path.is_file():
        raise DatasetError(img_path, "file is missing (COLMAP model needs cameras and images)")
    cams = _read_cameras_bin(cam_path) if binary else _read_cameras_txt(cam_path)
    images = _read_images_bin(img_path) if binary else _read_images_txt(img_path)
    image_root = root / "images"
    frames = []
    for index, (image_id, qvec, tvec, cam_id, name) in enumerate(sorted(images, key=lambda r: r[4])):
        if cam_id not in cams:
            raise DatasetError(img_path, f"image {name!r} uses camera {cam_id}, which {cam_path.name} lacks")
        cam = cams[cam_id]
        K, dist = camera_to_K(cam, cam_path)
        if np.linalg.norm(qvec) < 1e-9:
            raise DatasetError(img_path, f"image {name!r} has a zero quaternion")
        w2c = rigid_from_Rt(quat_wxyz_to_matrix(qvec), tvec)
        frames.append(Frame(name=name, split=options.split_of(index),
                            image_path=resolve_inside(image_root, name, img_path),
                            width=cam.width, height=cam.height, K_33=K, c2w_44=invert_rigid(w2c),
                            distortion=dist if options.undistort else Distortion()))
    if not frames:
        raise DatasetError(img_path, "model holds no images")
    return Capture(root=root, format=FORMAT, frames=frames, unit="unknown")


def write(capture: Capture, model: Path, binary: bool = False) -> None:
    """Write cameras, images and an empty points3D, one camera per distinct (size, K, distortion)."""
    model.mkdir(parents=True, exist_ok=True)
    cam_ids: dict[ColmapCamera, int] = {}
    rows = []
    for i, f in enumerate(capture.frames, 1):
        cam = K_to_camera(f.K_33, f.width, f.height, f.distortion)
        cam_id = cam_ids.setdefault(cam, len(cam_ids) + 1)
        w2c = invert_rigid(f.c2w_44)
        rows.append((i, matrix_to_quat_wxyz(w2c[:3, :3]), w2c[:3, 3], cam_id, f.name))
    if binary:
        with open(model / "cameras.bin", "wb") as fid:
            fid.write(struct.pack("<Q", len(cam_ids)))
            for cam, cid in cam_ids.items():
                fid.write(struct.pack("<iiQQ", cid, MODELS[cam.model][0], cam.width, cam.height))
                fid.write(struct.pack("<" + "d" * len(cam.params), *cam.params))
        with open(model / "images.bin", "wb") as fid:
            fid.write(struct.pack("<Q", len(rows)))
            for image_id, q, t, cid, name in rows:
                fid.write(struct.pack("<idddddddi", image_id, *q, *t, cid))
                fid.write(name.encode("utf-8") + b"\x00" + struct.pack("<Q", 0))
        (model / "points3D.bin").write_bytes(struct.pack("<Q", 0))
        return
    with open(model / "cameras.txt", "w") as fid:
        fid.write("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        for cam, cid in cam_ids.items():
            fid.write(f"{cid} {cam.model} {cam.width} {cam.height} " + " ".join(f"{v:.17g}" for v in cam.params) + "\n")
    with open(model / "images.txt", "w") as fid:
        fid.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for image_id, q, t, cid, name in rows:
            fid.write(f"{image_id} " + " ".join(f"{v:.17g}" for v in (*q, *t)) + f" {cid} {name}\n\n")
    (model / "points3D.txt").write_text("# 3D point list: none\n")
