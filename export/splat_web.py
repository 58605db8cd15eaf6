"""The ``.splat`` web format (antimatter15/splat and the viewers that copied it): 32 bytes a Gaussian,
no header: position 3 x float32, linear scale 3 x float32, RGBA 4 x uint8 (DC colour, opacity),
rotation 4 x uint8 (w, x, y, z mapped from [-1, 1] by q * 128 + 128). Lossy (colour, opacity and rotation
are quantised; SH above degree 0 dropped); sorted by size x opacity, largest first, as viewers expect."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_file
from .errors import AssetError
from .sh import rgb_to_dc
from .splats import SplatSet

_DTYPE = np.dtype([("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])


def write_splat(path: Path, splats: SplatSet) -> None:
    s = splats.checked(str(path))
    order = np.argsort(-(np.prod(s.scales_N3.astype(np.float64), axis=1) * s.opacities_N))
    rec = np.zeros(len(s), _DTYPE)
    rec["pos"], rec["scale"] = s.positions_N3[order], s.scales_N3[order]
    rgba = np.concatenate([s.colors_N3, s.opacities_N[:, None]], axis=1)[order]
    rec["rgba"] = np.clip(np.round(rgba * 255), 0, 255)
    rec["rot"] = np.clip(np.round(s.rotations_N4[order] * 128 + 128), 0, 255)
    with atomic_file(path, "wb") as f:
        rec.tofile(f)


def read_splat(path: Path) -> SplatSet:
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) == 0 or len(raw) % _DTYPE.itemsize:
        raise AssetError(path, f"{len(raw)} bytes is not a whole number of 32-byte .splat records")
    rec = np.frombuffer(raw, _DTYPE)
    rot = (rec["rot"].astype(np.float64) - 128) / 128
    rot /= np.maximum(np.linalg.norm(rot, axis=1, keepdims=True), 1e-12)
    rgba = rec["rgba"].astype(np.float64) / 255
    return SplatSet(rec["pos"], rot, rec["scale"], rgba[:, 3], rgb_to_dc(rgba[:, :3])[:, None, :]).checked(str(path))
