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

import json
import math
from pathlib import Path

import numpy as np

from . import cameras as cams_mod
from .atomic import atomic_file
from .cameras import CameraRecord
from .conventions import CV_TO_GL_44, wxyz_to_xyzw, xyzw_to_wxyz
from .errors import AssetError
from .sh import degree_of
from .splats import SplatSet

EXT = "KHR_gaussian_splatting"
COLOR_SPACE = "srgb_rec709_display"
_FLOAT, _UBYTE = 5126, 5121
_ARRAY_BUFFER = 34962


def _sh_attr(l: int, n: int) -> str:
    return f"{EXT}:SH_DEGREE_{l}_COEF_{n}"


class _Packer:
    """Lays arrays out in one binary buffer (a bufferView + accessor each) without copying them: the GLB
    writer streams them to the file, so peak memory stays near the arrays themselves."""

    def __init__(self, gltf):
        self.gltf, self.parts, self.offset = gltf, [], 0

    def add(self, a: np.ndarray, kind: str, component: int = _FLOAT, normalized: bool = False,
            minmax: bool = False) -> int:
        import pygltflib as g

        a = np.ascontiguousarray(a)
        self.gltf.bufferViews.append(g.BufferView(buffer=0, byteOffset=self.offset, byteLength=a.nbytes,
                                                  target=_ARRAY_BUFFER))
        acc = g.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component, count=len(a), type=kind,
                         normalized=normalized or None)
        if minmax:
            acc.min, acc.max = a.min(axis=0).tolist(), a.max(axis=0).tolist()
        self.gltf.accessors.append(acc)
        pad = (-a.nbytes) % 4
        self.parts.append((a, pad))
        self.offset += a.nbytes + pad
        return len(self.gltf.accessors) - 1

    def write_to(self, f) -> None:
        for a, pad in self.parts:
            f.write(memoryview(a).cast("B"))
            f.write(b"\0" * pad)

    def blob(self) -> bytes:
        return b"".join(a.tobytes() + b"\0" * pad for a, pad in self.parts)


def _write_glb(f, gltf, pk: _Packer) -> None:
    """GLB 2.0: 12-byte header, JSON chunk (space-padded), BIN chunk (zero-padded), streamed."""
    js = gltf.gltf_to_json().encode()
    js += b" " * ((-len(js)) % 4)
    bin_len = pk.offset
    total = 12 + 8 + len(js) + 8 + bin_len
    f.write(b"glTF" + (2).to_bytes(4, "little") + total.to_bytes(4, "little"))
    f.write(len(js).to_bytes(4, "little") + b"JSON" + js)
    f.write(bin_len.to_bytes(4, "little") + b"BIN\0")
    pk.write_to(f)


def _camera_node(g, gltf, cam: CameraRecord, R_33: np.ndarray):
    K = cam.K_33
    gltf.cameras.append(g.Camera(type="perspective", name=cam.name, perspective=g.Perspective(
        yfov=2 * math.atan(cam.height / (2 * K[1, 1])), aspectRatio=cam.width / cam.height, znear=0.01)))
    T = np.eye(4)
    T[:3, :3] = R_33
    M = T @ cam.c2w_44 @ CV_TO_GL_44
    extras = {"mace": {"K": K.tolist(), "width": cam.width, "height": cam.height, "status": cam.status,
                       "inliers": cam.inliers, "expert": cam.expert}}
    return g.Node(name=cam.name, camera=len(gltf.cameras) - 1, matrix=M.T.reshape(-1).tolist(), extras=extras)


def write_gltf(path: Path, splats: SplatSet, cameras: list[CameraRecord] = (), R_33: np.ndarray = np.eye(3),
               up: str = "") -> None:
    """Write ``.glb`` (binary) or ``.gltf`` (JSON with an embedded base64 buffer) atomically."""
    import pygltflib as g

    path = Path(path)
    s = splats.checked(str(path)).transformed(R_33)
    gltf = g.GLTF2(asset=g.Asset(version="2.0", generator="MACE",
                                 extras={"mace": {"world_to_gltf": np.asarray(R_33).tolist(), "up": up}}),
                   scene=0, scenes=[g.Scene(nodes=[0])], extensionsUsed=[EXT])
    pk = _Packer(gltf)
    rgba = np.concatenate([s.colors_N3, s.opacities_N[:, None]], axis=1)
    attrs = {"POSITION": pk.add(s.positions_N3, "VEC3", minmax=True),
             "COLOR_0": pk.add(np.round(rgba * 255).astype(np.uint8), "VEC4", _UBYTE, normalized=True),
             f"{EXT}:ROTATION": pk.add(wxyz_to_xyzw(s.rotations_N4).astype(np.float32), "VEC4"),
             f"{EXT}:SCALE": pk.add(s.scales_N3, "VEC3"),
             f"{EXT}:OPACITY": pk.add(s.opacities_N, "SCALAR")}
    for l in range(s.sh_degree + 1):
        for n in range(2 * l + 1):
            attrs[_sh_attr(l, n)] = pk.add(s.sh_NK3[:, l * l + n], "VEC3")
    prim = g.Primitive(attributes=attrs, mode=g.POINTS,
                       extensions={EXT: {"kernel": "ellipse", "colorSpace": COLOR_SPACE,
                                         "sortingMethod": "cameraDistance", "projection": "perspective"}})
    gltf.meshes.append(g.Mesh(name="splats", primitives=[prim]))
    gltf.nodes.append(g.Node(name="splats", mesh=0))
    cam_nodes = [_camera_node(g, gltf, c, np.asarray(R_33)) for c in cameras if c.localized]
    if cam_nodes:
        gltf.nodes.append(g.Node(name="cameras", children=list(range(2, 2 + len(cam_nodes)))))
        gltf.nodes += cam_nodes
        gltf.scenes[0].nodes.append(1)
    gltf.buffers.append(g.Buffer(byteLength=pk.offset))
    if path.suffix.lower() == ".glb":
        with atomic_file(path, "wb") as f:
            _write_glb(f, gltf, pk)
        return
    gltf.set_binary_blob(pk.blob())
    gltf.convert_buffers(g.BufferFormat.DATAURI)
    with atomic_file(path, "wb") as f:
        f.write(gltf.gltf_to_json().encode())


def _accessor_array(gltf, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc.type]
    dtype = {_FLOAT: np.float32, _UBYTE: np.uint8}[acc.componentType]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    a = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return a.reshape(acc.count, width) if width > 1 else a


def read_gltf(path: Path) -> tuple[SplatSet, list[CameraRecord]]:
    """Splats and cameras back in the engine world (the stored world_to_gltf undone)."""
    import pygltflib as g

    path = Path(path)
    try:
        gltf = g.GLTF2().load(str(path))
        blob = gltf.binary_blob() if path.suffix.lower() == ".glb" else None
        if blob is None:
            gltf.convert_buffers(g.BufferFormat.BINARYBLOB)
            blob = gltf.binary_blob()
    except Exception as e:  # pygltflib raises bare Exceptions / JSON errors for bad files
        raise AssetError(path, f"not a readable glTF file ({e})") from None
    prims = [p for m in gltf.meshes for p in m.primitives if p.extensions and EXT in p.extensions]
    if not prims:
        raise AssetError(path, f"no {EXT} primitive")
    a = prims[0].attributes  # a pygltflib Attributes object; extension semantics are plain attributes on it
    attr = {k: v for k, v in (a if isinstance(a, dict) else vars(a)).items() if v is not None}
    try:
        pos = _accessor_array(gltf, blob, attr["POSITION"])
        rot = xyzw_to_wxyz(_accessor_array(gltf, blob, attr[f"{EXT}:ROTATION"]).astype(np.float64))
        scale = _accessor_array(gltf, blob, attr[f"{EXT}:SCALE"])
        opac = _accessor_array(gltf, blob, attr[f"{EXT}:OPACITY"])
        coeffs = []
        for l in range(4):
            names = [_sh_attr(l, n) for n in range(2 * l + 1)]
            if not all(n in attr for n in names):
                break
            coeffs += [_accessor_array(gltf, blob, attr[n]) for n in names]
        degree_of(len(coeffs))
    except (KeyError, ValueError) as e:
        raise AssetError(path, f"incomplete {EXT} primitive ({e})") from None
    info = ((gltf.asset.extras or {}).get("mace") or {})
    R = np.asarray(info.get("world_to_gltf", np.eye(3)), dtype=np.float64)
    meta = {"up": info["up"]} if info.get("up") else {}
    s = SplatSet(pos, rot, scale, opac, np.stack(coeffs, axis=1), meta).checked(str(path)).transformed(R.T)
    cams = []
    for node in gltf.nodes:
        if node.camera is None:
            continue
        M = np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T
        e = (node.extras or {}).get("mace", {})
        K = np.asarray(e["K"]) if "K" in e else None
        if K is None:
            p = gltf.cameras[node.camera].perspective
            h = int(e.get("height", 1000))
            f = h / (2 * math.tan(p.yfov / 2))
            w = int(round(h * (p.aspectRatio or 1.0)))
            K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        d = {"name": node.name or f"camera_{node.camera}", "K": K.tolist(), "width": e.get("width", int(round(2 * K[0, 2] + 1))),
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
