"""Cambridge Landmarks: ``dataset_train.txt`` / ``dataset_test.txt`` + ``reconstruction.nvm``.

Pose files: 3 header lines, then ``seq/frame.png X Y Z W P Q R`` = camera centre (world) and the
world-to-camera rotation quaternion, w first (VisualSfM, OpenCV camera axes). The focal length of each
image comes from ``reconstruction.nvm`` (matched by path without extension: the NVM lists ``.jpg``),
at the image file's resolution; the principal point is the image centre.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from export.conventions import centred_intrinsics, matrix_to_quat_wxyz, quat_wxyz_to_matrix, rigid_from_Rt
from mace_engine.data.capture import Capture, Frame
from mace_engine.data.images import image_size
from mace_engine.data.options import ReadOptions
from mace_engine.data.paths import resolve_inside
from mace_engine.data.readers.textfiles import read_text
from mace_engine.errors import DatasetError

FORMAT = "cambridge"
POSE_FILES = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
NVM = "reconstruction.nvm"


def looks_like(root: Path) -> bool:
    return (root / POSE_FILES["train"]).is_file() or (root / POSE_FILES["test"]).is_file()


def _key(name: str) -> str:
    return str(Path(name).with_suffix("")).replace("\\", "/")


def read_nvm_focals(path: Path) -> dict[str, float]:
    if not path.is_file():
        raise DatasetError(path, "file is missing (Cambridge focal lengths come from it)")
    tokens = read_text(path).split("\n")
    lines = [t.strip() for t in tokens]
    if not lines or not lines[0].startswith("NVM_V3"):
        raise DatasetError(path, "not an NVM_V3 file")
    i = 1
    while i < len(lines) and not lines[i]:
        i += 1
    try:
        n = int(lines[i])
        focals = {}
        for line in lines[i + 1:i + 1 + n]:
            e = line.split()
            focals[_key(e[0])] = float(e[1])
    except (IndexError, ValueError) as err:
        raise DatasetError(path, f"bad camera list ({err})") from None
    if len(focals) != n:
        raise DatasetError(path, f"camera list is truncated: {len(focals)} of {n} cameras")
    return focals


def read(root: Path, options: ReadOptions = ReadOptions()) -> Capture:
    focals = read_nvm_focals(root / NVM)
    frames = []
    for split, fname in POSE_FILES.items():
        path = root / fname
        if not path.is_file():
            continue
        for lineno, line in enumerate(read_text(path).splitlines()[3:], 4):
            if not line.strip():
                continue
            e = line.split()
            try:
                name, C_3, q_4 = e[0], np.array(e[1:4], dtype=np.float64), np.array(e[4:8], dtype=np.float64)
                if len(e) != 8:
                    raise ValueError(f"expected 8 fields, found {len(e)}")
            except (IndexError, ValueError) as err:
                raise DatasetError(path, f"line {lineno}: bad pose line ({err})") from None
            if _key(name) not in focals:
                raise DatasetError(path, f"line {lineno}: {name} has no camera in {NVM}")
            image_path = resolve_inside(root, name, path)
            w, h = image_size(image_path)
            f = focals[_key(name)]
            K = centred_intrinsics(f, w, h)
            if not np.all(np.isfinite(q_4)) or np.linalg.norm(q_4) < 1e-9:
                raise DatasetError(path, f"line {lineno}: quaternion {q_4.tolist()} is not a rotation")
            R_c2w = quat_wxyz_to_matrix(q_4).T
            frames.append(Frame(name=name, split=split, image_path=image_path, width=w, height=h,
                                K_33=K, c2w_44=rigid_from_Rt(R_c2w, C_3)))
    if not frames:
        raise DatasetError(root, f"no frames in {POSE_FILES['train']} / {POSE_FILES['test']}")
    return Capture(root=root, format=FORMAT, frames=frames, unit="m")


def write(capture: Capture, root: Path) -> None:
    """Write pose files and an NVM with focal lengths (no points). The format holds one focal and a
    centred principal point per image: other intrinsics raise ``ValueError``."""
    nvm_lines = []
    for split, fname in POSE_FILES.items():
        rows = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
        for f in capture.split(split):
            K = f.K_33
            if abs(K[0, 0] - K[1, 1]) > 1e-9 or abs(K[0, 2] - (f.width - 1) / 2) > 1e-9 \
                    or abs(K[1, 2] - (f.height - 1) / 2) > 1e-9:
                raise ValueError(f"{f.name}: Cambridge needs fx == fy and a centred principal point")
            q = matrix_to_quat_wxyz(f.c2w_44[:3, :3].T)
            rows.append(f"{f.name} " + " ".join(f"{v:.17g}" for v in (*f.center_3, *q)))
            nvm_lines.append(f"{Path(f.name).with_suffix('.jpg').as_posix()} {K[0, 0]:.17g} "
                             + " ".join(f"{v:.17g}" for v in (*q, *f.center_3)) + " 0 0")
        (root / fname).write_text("\n".join(rows) + "\n")
    (root / NVM).write_text("NVM_V3\n\n" + f"{len(nvm_lines)}\n" + "\n".join(nvm_lines) + "\n\n0\n")
