"""glTF 2.0 / GLB with ``KHR_gaussian_splatting`` (ratified spec), plus cameras as camera nodes.

One POINTS primitive: ``POSITION``; ``COLOR_0`` (normalised RGBA bytes: DC colour and opacity, so plain
viewers show coloured points); ``KHR_gaussian_splatting:ROTATION`` (x, y, z, w), ``:SCALE`` (linear),
``:OPACITY`` (linear), ``:SH_DEGREE_l_COEF_n``; extension object with ``kernel: ellipse`` and
``colorSpace: srgb_rec709_display``.

World frame: glTF is Y-up, so the engine world is rotated by ``R = y_up_rotation(up)`` (x_gltf = R x);
R is stored in ``asset.extras.mace.world_to_gltf`` and :func:`read_gltf` undoes it. Cameras become nodes
whose matrix is R @ c2w @ diag(1, -1, -1, 1) (glTF cameras look down -z with +y up); the exact K and image
size ride in the node's extras (a glTF camera has only a vertical FOV and an aspect ratio).
"""
from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import numpy as np

from . import cameras as cams_mod
from .atomic import atomic_file
from .cameras import CameraRecord
from .conventions import CV_TO_GL_44, centred_intrinsics, wxyz_to_xyzw, xyzw_to_wxyz
from .errors import AssetError
from .sh import degree_of
from .splats import SplatSet

EXT = "KHR_gaussian_splatting"
COLOR_SPACE = "srgb_rec709_display"
_FLOAT, _UBYTE = 5126, 5121
_POINTS = 0
_ARRAY_BUFFER = 34962


def _sh_attr(l: int, n: int) -> str:
    return f"{EXT}:SH_DEGREE_{l}_COEF_{n}"


class _Packer:
    """Lays arrays out in one binary buffer (a bufferView + accessor each) without copying them: the GLB
    writer streams them to the file, so peak memory stays near the arrays themselves."""

    def __init__(self, doc: dict):
        self.doc, self.parts, self.offset = doc, [], 0

    def add(self, a: np.ndarray, kind: str, component: int = _FLOAT, normalized: bool = False,
            minmax: bool = False) -> int:
        a = np.ascontiguousarray(a)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": self.offset, "byteLength": a.nbytes,
                                        "target": _ARRAY_BUFFER})
        acc = {"bufferView": len(self.doc["bufferViews"]) - 1, "componentType": component, "count": len(a),
               "type": kind}
        if normalized:
            acc["normalized"] = True
        if minmax:
            acc["min"], acc["max"] = a.min(axis=0).tolist(), a.max(axis=0).tolist()
        self.doc["accessors"].append(acc)
        pad = (-a.nbytes) % 4
        self.parts.append((a, pad))
        self.offset += a.nbytes + pad
        return len(self.doc["accessors"]) - 1

    def write_to(self, f) -> None:
        for a, pad in self.parts:
            f.write(memoryview(a).cast("B"))
            f.write(b"\0" * pad)

    def blob(self) -> bytes:
        return b"".join(a.tobytes() + b"\0" * pad for a, pad in self.parts)


def _json_bytes(doc: dict) -> bytes:
    """glTF JSON; empty top-level arrays are left out (the spec requires arrays to be non-empty)."""
    return json.dumps({k: v for k, v in doc.items() if v != []}, separators=(",", ":")).encode()


def _write_glb(f, doc: dict, pk: _Packer) -> None:
    """GLB 2.0: 12-byte header, JSON chunk (space-padded), BIN chunk (zero-padded), streamed."""
    js = _json_bytes(doc)
    js += b" " * ((-len(js)) % 4)
    bin_len = pk.offset
    total = 12 + 8 + len(js) + 8 + bin_len
    f.write(b"glTF" + (2).to_bytes(4, "little") + total.to_bytes(4, "little"))
    f.write(len(js).to_bytes(4, "little") + b"JSON" + js)
    f.write(bin_len.to_bytes(4, "little") + b"BIN\0")
    pk.write_to(f)


def _camera_node(doc: dict, cam: CameraRecord, R_33: np.ndarray) -> dict:
    K = cam.K_33
    doc["cameras"].append({"type": "perspective", "name": cam.name, "perspective": {
        "yfov": 2 * math.atan(cam.height / (2 * K[1, 1])), "aspectRatio": cam.width / cam.height, "znear": 0.01}})
    T = np.eye(4)
    T[:3, :3] = R_33
    M = T @ cam.c2w_44 @ CV_TO_GL_44
    extras = {"mace": {"K": K.tolist(), "width": cam.width, "height": cam.height, "status": cam.status,
                       "inliers": cam.inliers, "expert": cam.expert}}
    return {"name": cam.name, "camera": len(doc["cameras"]) - 1, "matrix": M.T.reshape(-1).tolist(), "extras": extras}


def write_gltf(path: Path, splats: SplatSet, cameras: list[CameraRecord] = (), R_33: np.ndarray = np.eye(3),
               up: str = "") -> None:
    """Write ``.glb`` (binary) or ``.gltf`` (JSON with an embedded base64 buffer) atomically. Plain JSON
    and numpy: no glTF library needed (the Blender add-on uses this inside any Blender)."""
    path = Path(path)
    s = splats.checked(str(path)).transformed(R_33)
    doc = {"asset": {"version": "2.0", "generator": "MACE",
                     "extras": {"mace": {"world_to_gltf": np.asarray(R_33).tolist(), "up": up}}},
           "extensionsUsed": [EXT], "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [], "meshes": [],
           "cameras": [], "accessors": [], "bufferViews": [], "buffers": []}
    pk = _Packer(doc)
    rgba = np.concatenate([s.colors_N3, s.opacities_N[:, None]], axis=1)
    attrs = {"POSITION": pk.add(s.positions_N3, "VEC3", minmax=True),
             "COLOR_0": pk.add(np.round(rgba * 255).astype(np.uint8), "VEC4", _UBYTE, normalized=True),
             f"{EXT}:ROTATION": pk.add(wxyz_to_xyzw(s.rotations_N4).astype(np.float32), "VEC4"),
             f"{EXT}:SCALE": pk.add(s.scales_N3, "VEC3"),
             f"{EXT}:OPACITY": pk.add(s.opacities_N, "SCALAR")}
    for l in range(s.sh_degree + 1):
        for n in range(2 * l + 1):
            attrs[_sh_attr(l, n)] = pk.add(s.sh_NK3[:, l * l + n], "VEC3")
    prim = {"attributes": attrs, "mode": _POINTS,
            "extensions": {EXT: {"kernel": "ellipse", "colorSpace": COLOR_SPACE,
                                 "sortingMethod": "cameraDistance", "projection": "perspective"}}}
    doc["meshes"].append({"name": "splats", "primitives": [prim]})
    doc["nodes"].append({"name": "splats", "mesh": 0})
    cam_nodes = [_camera_node(doc, c, np.asarray(R_33)) for c in cameras if c.localized]
    if cam_nodes:
        doc["nodes"].append({"name": "cameras", "children": list(range(2, 2 + len(cam_nodes)))})
        doc["nodes"] += cam_nodes
        doc["scenes"][0]["nodes"].append(1)
    doc["buffers"].append({"byteLength": pk.offset})
    if path.suffix.lower() == ".glb":
        with atomic_file(path, "wb") as f:
            _write_glb(f, doc, pk)
        return
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(pk.blob()).decode()
    with atomic_file(path, "wb") as f:
        f.write(_json_bytes(doc))


def _load(path: Path) -> tuple[dict, bytes]:
    """The JSON document and the binary buffer of a .glb or a .gltf (embedded or external buffer)."""
    raw = path.read_bytes()
    if raw[:4] == b"glTF":
        if len(raw) < 20 or int.from_bytes(raw[8:12], "little") != len(raw):
            raise ValueError("truncated GLB (length in the header does not match the file)")
        n = int.from_bytes(raw[12:16], "little")
        if raw[16:20] != b"JSON" or 20 + n > len(raw):
            raise ValueError("GLB without a JSON chunk")
        doc = json.loads(raw[20:20 + n])
        rest = raw[20 + n:]
        blob = rest[8:8 + int.from_bytes(rest[:4], "little")] if len(rest) >= 8 and rest[4:8] == b"BIN\0" else b""
        return doc, blob
    doc = json.loads(raw)
    buffers = doc.get("buffers") or [{}]
    uri = buffers[0].get("uri", "")
    if uri.startswith("data:"):
        return doc, base64.b64decode(uri.split(",", 1)[1])
    ref = (path.parent / uri).resolve()
    if not uri or Path(uri).is_absolute() or path.parent.resolve() not in ref.parents:
        raise ValueError(f"buffer uri {uri!r} is not a file beside the glTF")
    return doc, ref.read_bytes()


def _accessor_array(doc: dict, blob: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    dtype = {_FLOAT: np.float32, _UBYTE: np.uint8}[acc["componentType"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    a = np.frombuffer(blob, dtype=dtype, count=acc["count"] * width, offset=start)
    return a.reshape(acc["count"], width) if width > 1 else a


def _node_matrix(node: dict) -> np.ndarray:
    """A node's local 4x4 (its ``matrix``, or T * R * S)."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    M = np.eye(4)
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    M[:3, :3] = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]) * node.get("scale", [1, 1, 1])
    M[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return M


def read_gltf(path: Path) -> tuple[SplatSet, list[CameraRecord]]:
    """Splats and cameras back in the engine world (the stored world_to_gltf undone)."""
    path = Path(path)
    try:
        doc, blob = _load(path)
    except (OSError, ValueError, KeyError, IndexError, TypeError) as e:  # JSON errors are ValueErrors
        raise AssetError(path, f"not a readable glTF file ({e})") from None
    prims = [p for m in doc.get("meshes", []) for p in m.get("primitives", []) if EXT in (p.get("extensions") or {})]
    if not prims:
        raise AssetError(path, f"no {EXT} primitive")
    attr = prims[0]["attributes"]
    try:
        pos = _accessor_array(doc, blob, attr["POSITION"])
        rot = xyzw_to_wxyz(_accessor_array(doc, blob, attr[f"{EXT}:ROTATION"]).astype(np.float64))
        scale = _accessor_array(doc, blob, attr[f"{EXT}:SCALE"])
        opac = _accessor_array(doc, blob, attr[f"{EXT}:OPACITY"])
        coeffs = []
        for l in range(4):
            names = [_sh_attr(l, n) for n in range(2 * l + 1)]
            if not all(n in attr for n in names):
                break
            coeffs += [_accessor_array(doc, blob, attr[n]) for n in names]
        degree_of(len(coeffs))
    except (KeyError, ValueError, IndexError) as e:
        raise AssetError(path, f"incomplete {EXT} primitive ({e})") from None
    info = (doc.get("asset", {}).get("extras") or {}).get("mace") or {}
    R = np.asarray(info.get("world_to_gltf", np.eye(3)), dtype=np.float64)
    meta = {"up": info["up"]} if info.get("up") else {}
    s = SplatSet(pos, rot, scale, opac, np.stack(coeffs, axis=1), meta).checked(str(path)).transformed(R.T)
    cams = []
    for node in doc.get("nodes", []):
        if node.get("camera") is None:
            continue
        M = _node_matrix(node)
        e = (node.get("extras") or {}).get("mace", {})
        K = np.asarray(e["K"]) if "K" in e else None
        if K is None:
            p = doc["cameras"][node["camera"]]["perspective"]
            h = int(e.get("height", 1000))
            f = h / (2 * math.tan(p["yfov"] / 2))
            w = int(round(h * (p.get("aspectRatio") or 1.0)))
            K = centred_intrinsics(f, w, h)
        name = node.get("name") or f"camera_{node['camera']}"
        d = {"name": name, "K": K.tolist(), "width": e.get("width", int(round(2 * K[0, 2] + 1))),
             "height": e.get("height", int(round(2 * K[1, 2] + 1))), "c2w": (M @ CV_TO_GL_44).tolist(),
             "status": e.get("status", "localized"), "inliers": e.get("inliers", 0), "expert": e.get("expert")}
        cams.append(cams_mod.camera_from_dict(d, str(path)))
    return s, cams_mod.transformed(cams, R.T)


def gltf_json(path: Path) -> dict:
    """The JSON part of a .gltf / .glb (for tests and ``mace info``)."""
    raw = Path(path).read_bytes()
    if raw[:4] == b"glTF":
        n = int.from_bytes(raw[12:16], "little")
        return json.loads(raw[20:20 + n])
    return json.loads(raw)
