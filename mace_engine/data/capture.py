"""The in-memory model of a capture: frames with image, intrinsics, pose, split."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from export.conventions import estimate_up, project_to_so3, rotation_error
from mace_engine.errors import DatasetError

SPLITS = ("train", "test")
RIGID_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Distortion:
    """OpenCV lens distortion (k1, k2, p1, p2, k3) of the image file; zeros mean pinhole."""

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def coeffs(self) -> np.ndarray:
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=np.float64)

    @property
    def is_zero(self) -> bool:
        return not np.any(self.coeffs())


@dataclass(frozen=True, eq=False)
class Frame:
    """One image of a capture.

    ``K_33``: intrinsics at the image file's resolution (``width`` x ``height`` pixels), OpenCV pixel
    convention. ``c2w_44``: camera-to-world, OpenCV camera axes (x right, y down, z forward), in the
    capture's unit. ``distortion``: of the file; images are undistorted on load (same K). ``depth_path``:
    optional planar depth z (``.npy`` float32, capture unit, 0 = unknown).
    """

    name: str
    split: str
    image_path: Path
    width: int
    height: int
    K_33: np.ndarray
    c2w_44: np.ndarray
    distortion: Distortion = field(default_factory=Distortion)
    depth_path: Path | None = None

    @property
    def center_3(self) -> np.ndarray:
        return self.c2w_44[:3, 3]

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "split": self.split,
            "width": self.width,
            "height": self.height,
            "K": self.K_33.tolist(),
            "c2w": self.c2w_44.tolist(),
        }


@dataclass
class Capture:
    """A scene capture: frames (train and test) in one world frame.

    ``unit``: the world's unit, ``"m"`` where known to be metric, else ``"unknown"``. ``up``: the world
    axis that points up ("+z", "-y", ...) where the capture says so (the synthetic towns: "+z"), else None.
    """

    root: Path
    format: str
    frames: list[Frame]
    unit: str = "m"
    up: str | None = None

    def split(self, name: str) -> list[Frame]:
        if name not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, not {name!r}")
        return [f for f in self.frames if f.split == name]

    def frame(self, name: str) -> Frame:
        for f in self.frames:
            if f.name == name:
                return f
        raise KeyError(name)

    def up_axis(self) -> str:
        """The world axis that points up: the one the capture records, else the one its cameras imply
        (held roughly upright: minus their mean OpenCV y axis). COLMAP worlds have no fixed up and
        instant-ngp / nerfstudio ones are usually +z, so no single guess fits a capture that records none."""
        return self.up or estimate_up(np.stack([f.c2w_44 for f in self.frames]))

    def camera_centers(self, split: str | None = None) -> np.ndarray:
        frames = self.frames if split is None else self.split(split)
        return np.array([f.center_3 for f in frames]).reshape(-1, 3)

    def validate(self, require_splits: tuple[str, ...] = SPLITS) -> "Capture":
        """Check every frame (finite rigid pose, positive focal, positive size) and non-empty splits;
        rotations are then projected onto SO(3)."""
        for f in self.frames:
            validate_frame(f)
        for s in require_splits:
            if not self.split(s):
                raise DatasetError(self.root, f"the {s!r} split is empty ({self.format} format)")
        # Rigid within tolerance: snap to an exact rotation, so every format (quaternions included)
        # describes the same pose; ground-truth files are often orthonormal only to ~1e-6.
        for f in self.frames:
            c2w = np.array(f.c2w_44, dtype=np.float64)
            c2w[:3, :3] = project_to_so3(c2w[:3, :3])
            object.__setattr__(f, "c2w_44", c2w)
        names = [f.name for f in self.frames]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})[0]
            raise DatasetError(self.root, f"frame name {dup!r} appears more than once")
        return self


def validate_frame(f: Frame) -> None:
    where = f.image_path
    c2w = np.asarray(f.c2w_44)
    if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
        raise DatasetError(where, f"pose of frame {f.name!r} is not a finite 4x4 matrix")
    if not np.allclose(c2w[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetError(where, f"pose of frame {f.name!r} has bottom row {c2w[3].tolist()}, not [0, 0, 0, 1]")
    err = rotation_error(c2w[:3, :3])
    if err > RIGID_TOLERANCE:
        raise DatasetError(where, f"pose of frame {f.name!r} is not rigid: rotation not orthonormal "
                                  f"(max |R^T R - I| = {err:.3g} > {RIGID_TOLERANCE}, or det <= 0)")
    K = np.asarray(f.K_33)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise DatasetError(where, f"intrinsics of frame {f.name!r} are not a finite 3x3 matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(where, f"frame {f.name!r} has non-positive focal length ({K[0, 0]:g}, {K[1, 1]:g})")
    if f.width <= 0 or f.height <= 0:
        raise DatasetError(where, f"frame {f.name!r} has image size {f.width}x{f.height}")
    if not np.all(np.isfinite(f.distortion.coeffs())):
        raise DatasetError(where, f"frame {f.name!r} has a non-finite distortion coefficient "
                                  f"(k1 k2 p1 p2 k3 = {' '.join(f'{c:g}' for c in f.distortion.coeffs())})")
