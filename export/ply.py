"""INRIA 3DGS PLY (binary little-endian), the layout every splat tool reads.

Properties, in order: ``x y z nx ny nz f_dc_0..2 [f_rest_0..] opacity scale_0..2 rot_0..3`` (float32), with
opacity stored as a logit, scales as natural logs, rotation as (w, x, y, z), and ``f_rest`` channel-major
(all red coefficients of degree >= 1, then green, then blue). Degree 0 writes 17 properties; ``full_sh``
pads to degree 3 (62 properties) for older importers that expect them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from export.atomic import atomic_file
from export.errors import AssetError
from export.sh import degree_of, n_coeffs
from export.splats import SplatSet

#: Opacities are clamped into this range before the logit (0 and 1 have none).
OPACITY_EPS = 1e-6
#: Scales are clamped to at least this before the log.
MIN_SCALE = 1e-12


def _dtype(n_rest: int) -> np.dtype:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(n_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return np.dtype([(n, "<f4") for n in names])


def to_records(s: SplatSet, full_sh: bool = False) -> np.ndarray:
    K = n_coeffs(3) if full_sh else s.sh_NK3.shape[1]
    rest_NK3 = np.zeros((len(s), K - 1, 3), np.float32)
    rest_NK3[:, : s.sh_NK3.shape[1] - 1] = s.sh_NK3[:, 1:]
    rec = np.zeros(len(s), _dtype(3 * (K - 1)))
    for i, c in enumerate("xyz"):
        rec[c] = s.positions_N3[:, i]
    for i in range(3):
        rec[f"f_dc_{i}"] = s.sh_NK3[:, 0, i]
        rec[f"scale_{i}"] = np.log(np.maximum(s.scales_N3[:, i].astype(np.float64), MIN_SCALE))
    rest_3M = rest_NK3.transpose(2, 1, 0).reshape(3 * (K - 1), len(s))  # channel-major
    for i in range(3 * (K - 1)):
        rec[f"f_rest_{i}"] = rest_3M[i]
    o = np.clip(s.opacities_N.astype(np.float64), OPACITY_EPS, 1 - OPACITY_EPS)
    rec["opacity"] = np.log(o) - np.log1p(-o)
    for i in range(4):
        rec[f"rot_{i}"] = s.rotations_N4[:, i]
    return rec


def write_ply(path: Path, splats: SplatSet, full_sh: bool = False) -> None:
    """Write ``splats`` (checked first) atomically."""
    s = splats.checked(str(path))
    rec = to_records(s, full_sh)
    meta = [f"comment mace_{k} {v}" for k, v in sorted(s.meta.items()) if k in ("up", "unit") and v]
    header = ["ply", "format binary_little_endian 1.0", "comment MACE Gaussian splats (INRIA 3DGS layout)", *meta,
              f"element vertex {len(s)}"] + [f"property float {n}" for n in rec.dtype.names] + ["end_header"]
    with atomic_file(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        rec.tofile(f)


def read_ply(path: Path) -> SplatSet:
    """Read an INRIA-layout PLY (any SH degree 0..3, any property order) with ``plyfile``."""
    from plyfile import PlyData, PlyParseError

    path = Path(path)
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"].data
    except (OSError, PlyParseError, KeyError, ValueError) as e:
        raise AssetError(path, f"not a readable splat PLY ({e})") from None
    names = set(v.dtype.names)
    need = {"x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3"}
    if not need <= names:
        raise AssetError(path, f"not a 3DGS PLY: missing properties {sorted(need - names)}")
    n_rest = sum(1 for n in names if n.startswith("f_rest_"))
    K = n_rest // 3 + 1
    try:
        if n_rest % 3:
            raise ValueError
        degree_of(K)
    except ValueError:
        raise AssetError(path, f"{n_rest} f_rest properties is not 3 * ((d + 1)^2 - 1)") from None
    n = len(v)
    sh_NK3 = np.zeros((n, K, 3), np.float32)
    for i in range(3):
        sh_NK3[:, 0, i] = v[f"f_dc_{i}"]
    if K > 1:
        rest = np.stack([v[f"f_rest_{i}"] for i in range(n_rest)])  # (3 (K-1), N), channel-major
        sh_NK3[:, 1:] = rest.reshape(3, K - 1, n).transpose(2, 1, 0)
        if not sh_NK3[:, 1:].any():  # zero padding written for old importers: keep the real degree
            sh_NK3 = sh_NK3[:, :1]
    pos = np.stack([v["x"], v["y"], v["z"]], axis=1)
    scales = np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], axis=1).astype(np.float64))
    rot = np.stack([v[f"rot_{i}"] for i in range(4)], axis=1).astype(np.float64)
    rot /= np.maximum(np.linalg.norm(rot, axis=1, keepdims=True), 1e-30)
    opac = 1.0 / (1.0 + np.exp(-v["opacity"].astype(np.float64)))
    meta = {}
    for c in ply.comments:
        key, _, value = c.partition(" ")
        if key in ("mace_up", "mace_unit") and value:
            meta[key[5:]] = value.strip()
    return SplatSet(pos, rot, scales, opac, sh_NK3, meta).checked(str(path))
