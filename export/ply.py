"""INRIA 3DGS PLY (binary little-endian), the layout every splat tool reads.

Properties, in order: ``x y z nx ny nz f_dc_0..2 [f_rest_0..] opacity scale_0..2 rot_0..3`` (float32), with
opacity stored as a logit, scales as natural logs, rotation as (w, x, y, z), and ``f_rest`` channel-major
(all red coefficients of degree >= 1, then green, then blue). Degree 0 writes 17 properties; ``full_sh``
pads to degree 3 (62 properties) for older importers that expect them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_file
from .errors import AssetError
from .sh import degree_of, n_coeffs
from .splats import SplatSet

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


_PLY_TYPES = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1", "uint8": "u1",
              "char": "i1", "int8": "i1", "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
              "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4"}


def read_ply_vertices(path: Path) -> tuple[np.ndarray, list[str]]:
    """The vertex element of a binary PLY as a structured array, and the header comments.

    A small reader of its own (numpy only) so the Blender add-on needs no plyfile; the tests check our
    files with plyfile too. Handles both endiannesses and scalar properties of any type and order."""
    path = Path(path)
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise AssetError(path, "not a PLY file (no 'ply' magic)")
        fmt, comments, elements = None, [], []
        while True:
            line = f.readline()
            if not line:
                raise AssetError(path, "PLY header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words:
                continue
            if words[0] == "end_header":
                break
            if words[0] == "comment":
                comments.append(" ".join(words[1:]))
                continue
            line_text = " ".join(words)
            if words[0] == "format" and len(words) >= 2:
                fmt = words[1]
            elif words[0] == "element" and len(words) == 3 and words[2].isascii() and words[2].isdigit():
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and len(words) >= 3:
                if not elements:
                    raise AssetError(path, "PLY property before any element")
                if words[1] == "list" or words[1] not in _PLY_TYPES or len(words) != 3:
                    raise AssetError(path, f"unsupported PLY property {' '.join(words[1:])!r}")
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            elif words[0] in ("format", "element", "property"):
                raise AssetError(path, f"malformed PLY header line {line_text[:80]!r}")
        order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
        if order is None:
            raise AssetError(path, f"PLY format {fmt!r} is not supported (binary PLY only, as 3DGS writes)")
        offset = f.tell()
    skip = 0
    for name, count, props in elements:
        try:
            dtype = np.dtype([(p, order + t) for p, t in props])
        except ValueError as e:  # e.g. two properties of one name
            raise AssetError(path, f"PLY element {name!r} has unusable properties ({e})") from None
        if name == "vertex":
            have = path.stat().st_size - offset - skip
            if count * dtype.itemsize > have:  # before allocating: a damaged count can ask for hundreds of GB
                raise AssetError(path, f"PLY is truncated: the header says {count} vertices of {dtype.itemsize} "
                                       f"bytes, the file has {max(have, 0)} bytes for them")
            try:
                v = np.fromfile(path, dtype=dtype, count=count, offset=offset + skip)
            except ValueError as e:
                raise AssetError(path, f"PLY data unreadable ({e})") from None
            return v, comments
        skip += dtype.itemsize * count
    raise AssetError(path, "PLY has no vertex element")


def read_ply(path: Path) -> SplatSet:
    """Read an INRIA-layout PLY (any SH degree 0..3, any property order)."""
    path = Path(path)
    v, comments = read_ply_vertices(path)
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
    for c in comments:
        key, _, value = c.partition(" ")
        if key in ("mace_up", "mace_unit") and value:
            meta[key[5:]] = value.strip()
    return SplatSet(pos, rot, scales, opac, sh_NK3, meta).checked(str(path))
