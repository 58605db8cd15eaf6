"""Cameras that travel with a splat set: the mapping cameras and the localized query photos.

``c2w_44`` is camera-to-world in **OpenCV camera axes** (x right, y down, z forward) in the engine world;
``K_33`` is in OpenCV pixel convention at ``width`` x ``height``. ``mace localize`` writes the same fields
in its poses.json, which :func:`read_poses_json` reads.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .conventions import rotation_error
from .errors import AssetError

# The photo types the engine reads (mace_engine.data.readers.ace.IMAGE_SUFFIXES) and the add-on offers to localize:
# one list here, the layer both of them import.
PHOTO_SUFFIXES = (".bmp", ".jpeg", ".jpg", ".png", ".tif", ".tiff", ".webp")


@dataclass
class CameraRecord:
    name: str
    K_33: np.ndarray
    width: int
    height: int
    c2w_44: np.ndarray | None  # None: not localized
    status: str = "localized"
    inliers: int = 0
    expert: int | None = None
    extras: dict = field(default_factory=dict)

    @property
    def localized(self) -> bool:
        return self.c2w_44 is not None

    def to_dict(self) -> dict:
        return {"name": self.name, "K": np.asarray(self.K_33).tolist(), "width": self.width, "height": self.height,
                "c2w": None if self.c2w_44 is None else np.asarray(self.c2w_44).tolist(), "status": self.status,
                "localized": self.localized, "inliers": self.inliers, "expert": self.expert, **self.extras}


def camera_from_dict(d: dict, where: str) -> CameraRecord:
    if not isinstance(d, dict):
        raise AssetError(where, f"a camera entry is a {type(d).__name__}, not an object")
    try:
        K = np.asarray(d["K"], dtype=np.float64).reshape(3, 3)
        c2w = None if d.get("c2w") is None else np.asarray(d["c2w"], dtype=np.float64).reshape(4, 4)
        name, width, height = str(d["name"]), int(d["width"]), int(d["height"])
        inliers = int(d.get("inliers") or 0)
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise AssetError(where, f"camera entry {d.get('name', '?')!r} is malformed ({e!r})") from None
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or width <= 0 or height <= 0:
        raise AssetError(where, f"camera {name!r}: bad intrinsics or image size")
    if c2w is not None and (not np.isfinite(c2w).all() or rotation_error(c2w[:3, :3]) > 1e-3):
        raise AssetError(where, f"camera {name!r}: c2w is not a rigid transform")
    status = d.get("status") or ("localized" if c2w is not None else "not localized")
    known = {"name", "K", "width", "height", "c2w", "status", "localized", "inliers", "expert"}
    return CameraRecord(name, K, width, height, c2w, status, inliers, d.get("expert"),
                        {k: v for k, v in d.items() if k not in known and k in ("image", "inlier_ratio", "reason")})


def read_poses_json(path: Path) -> list[CameraRecord]:
    """Cameras from a ``mace localize`` poses.json (``{"frames": [...]}``) or a bare list of entries."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise AssetError(path, f"cannot read cameras ({e})") from None
    rows = data.get("frames") if isinstance(data, dict) else data
    if not isinstance(rows, list):
        raise AssetError(path, 'expected {"frames": [...]} or a list of cameras')
    return [camera_from_dict(r, str(path)) for r in rows]


def transformed(cams: list[CameraRecord], R_33: np.ndarray) -> list[CameraRecord]:
    """Cameras in a world rotated by ``R_33`` (x' = R x); camera axes unchanged."""
    T = np.eye(4)
    T[:3, :3] = R_33
    return [CameraRecord(c.name, c.K_33, c.width, c.height, None if c.c2w_44 is None else T @ c.c2w_44, c.status,
                         c.inliers, c.expert, dict(c.extras)) for c in cams]
