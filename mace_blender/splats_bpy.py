"""Gaussian splats in Blender, with their data intact (exports read it back).

Both representations carry the attributes of Blender 5.3's native Gaussian splats, one point per Gaussian
at its centre, in the engine world (the object a child of the scene's "MACE World" empty, ``world_bpy``,
which stands that world upright in Blender's): ``scale`` (linear, FLOAT_VECTOR), ``rotation`` (QUATERNION,
w x y z), ``radiance:base`` (SH DC r g b + linear opacity, FLOAT_COLOR), ``radiance:sh_0..14`` (higher SH
coefficients, FLOAT_VECTOR).
- Blender >= 5.3: a POINTCLOUD with ``type = 'GAUSSIAN_SPLAT'``, which Cycles and EEVEE render as splats.
- Older Blenders: a mesh of N vertices with the same attributes plus ``Col`` (display colour), shown by a
  Geometry Nodes modifier as points (``Density`` keeps that share of them, so millions stay interactive;
  ``Point Size`` in metres).
"""
from __future__ import annotations

import bpy
import numpy as np

from . import world_bpy
from .assets import io
from .assets import splats as splats_mod

GROUP = "MACE Splat Display"
NATIVE_SPLATS = bpy.app.version >= (5, 3, 0)


def _display_group() -> bpy.types.NodeTree:
    ng = bpy.data.node_groups.get(GROUP)
    if ng is not None:
        return ng
    ng = bpy.data.node_groups.new(GROUP, "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    dens = ng.interface.new_socket("Density", in_out="INPUT", socket_type="NodeSocketFloat")
    dens.default_value, dens.min_value, dens.max_value = 1.0, 0.0, 1.0
    size = ng.interface.new_socket("Point Size", in_out="INPUT", socket_type="NodeSocketFloat")
    size.default_value = 0.02
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    n = ng.nodes
    gin, gout = n.new("NodeGroupInput"), n.new("NodeGroupOutput")
    rnd = n.new("FunctionNodeRandomValue")
    rnd.data_type = "BOOLEAN"
    delete = n.new("GeometryNodeDeleteGeometry")
    inv = n.new("FunctionNodeBooleanMath")
    inv.operation = "NOT"
    to_pts = n.new("GeometryNodeMeshToPoints")
    L = ng.links
    L.new(gin.outputs["Density"], rnd.inputs["Probability"])
    L.new(rnd.outputs[3], inv.inputs[0])  # the BOOLEAN output
    L.new(gin.outputs["Geometry"], delete.inputs["Geometry"])
    L.new(inv.outputs[0], delete.inputs["Selection"])
    L.new(delete.outputs["Geometry"], to_pts.inputs["Mesh"])
    L.new(gin.outputs["Point Size"], to_pts.inputs["Radius"])
    L.new(to_pts.outputs["Points"], gout.inputs["Geometry"])
    return ng


def _set(mesh, name: str, kind: str, values: np.ndarray) -> None:
    attr = mesh.attributes.new(name, kind, "POINT")
    key = {"FLOAT": "value", "FLOAT_VECTOR": "vector", "FLOAT_COLOR": "color", "QUATERNION": "value"}[kind]
    attr.data.foreach_set(key, np.ascontiguousarray(values, dtype=np.float32).reshape(-1))


def _get(mesh, name: str, kind: str, width: int) -> np.ndarray:
    attr = mesh.attributes[name]
    key = {"FLOAT": "value", "FLOAT_VECTOR": "vector", "FLOAT_COLOR": "color", "QUATERNION": "value"}[kind]
    out = np.empty(len(attr.data) * width, dtype=np.float32)
    attr.data.foreach_get(key, out)
    return out.reshape(-1, width) if width > 1 else out


def _set_splat_attributes(data, s: "splats_mod.SplatSet") -> None:
    _set(data, "scale", "FLOAT_VECTOR", s.scales_N3)
    _set(data, "rotation", "QUATERNION", s.rotations_N4)
    _set(data, "radiance:base", "FLOAT_COLOR", np.concatenate([s.sh_NK3[:, 0], s.opacities_N[:, None]], axis=1))
    for i in range(s.sh_NK3.shape[1] - 1):
        _set(data, f"radiance:sh_{i}", "FLOAT_VECTOR", s.sh_NK3[:, i + 1])


def _native_data(s: "splats_mod.SplatSet", name: str):
    pc = bpy.data.pointclouds.new(name)
    pc.resize(len(s))
    pc.type = "GAUSSIAN_SPLAT"
    pc.attributes["position"].data.foreach_set("vector", s.positions_N3.astype(np.float32).reshape(-1))
    _set_splat_attributes(pc, s)
    return pc


def _mesh_data(s: "splats_mod.SplatSet", name: str):
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(s))
    mesh.vertices.foreach_set("co", s.positions_N3.astype(np.float32).reshape(-1))
    _set_splat_attributes(mesh, s)
    _set(mesh, "Col", "FLOAT_COLOR", np.concatenate([s.colors_N3, np.ones((len(s), 1))], axis=1))
    mesh.update()
    return mesh


def import_splats(s: "splats_mod.SplatSet", name: str, collection=None, density: float | None = None,
                  native: bool | None = None, cameras=(), upright: bool = True) -> bpy.types.Object:
    """A splat object in ``collection`` (default: the scene's). ``native`` (default: Blender >= 5.3) makes
    a GAUSSIAN_SPLAT point cloud; otherwise a mesh whose display ``density`` defaults to about 200k points.
    The object is a child of the scene's MACE World: the one there is, else with ``upright`` a new one
    standing the splats' up axis (recorded in their file, else the one ``cameras`` imply, else -y) at
    Blender's +Z."""
    s = s.checked(name)
    world = world_bpy.ensure_world(io.resolve_up("auto", s, list(cameras)), upright)
    n = len(s)
    native = NATIVE_SPLATS if native is None else native
    obj = bpy.data.objects.new(name, _native_data(s, name) if native else _mesh_data(s, name))
    obj["mace_splats"] = True
    obj["mace_sh_degree"] = s.sh_degree
    obj["mace_up"] = s.meta.get("up") or ""
    obj["mace_unit"] = s.meta.get("unit") or ""  # so an export says the capture's unit as its file did
    if not native:
        mod = obj.modifiers.new("Splat Display", "NODES")
        mod.node_group = _display_group()
        ident = {item.name: item.identifier for item in mod.node_group.interface.items_tree if item.in_out == "INPUT"}
        mod[ident["Density"]] = float(density if density is not None else min(1.0, 200_000 / max(n, 1)))
        mod[ident["Point Size"]] = float(np.median(s.scales_N3) * 1.5)
    (collection or bpy.context.scene.collection).objects.link(obj)
    world_bpy.place(obj, np.eye(4), world)
    return obj


def splats_from_object(obj: bpy.types.Object) -> "splats_mod.SplatSet":
    """The splat set an object holds, in the engine world (its transform there, ``world_bpy.engine_matrix``,
    applied to centres and rotations; scales multiplied by its uniform scale)."""
    mesh = obj.data  # a Mesh or a (GAUSSIAN_SPLAT) PointCloud: the same attributes
    pos = _get(mesh, "position", "FLOAT_VECTOR", 3)
    base = _get(mesh, "radiance:base", "FLOAT_COLOR", 4)
    degree = int(obj.get("mace_sh_degree", 0))
    sh = [base[:, None, :3]] + [_get(mesh, f"radiance:sh_{i}", "FLOAT_VECTOR", 3)[:, None] for i in range((degree + 1) ** 2 - 1)]
    s = splats_mod.SplatSet(pos, _get(mesh, "rotation", "QUATERNION", 4), _get(mesh, "scale", "FLOAT_VECTOR", 3),
                            base[:, 3], np.concatenate(sh, axis=1),
                            {k: obj.get(f"mace_{k}") for k in ("up", "unit") if obj.get(f"mace_{k}")})
    M = world_bpy.engine_matrix(obj)
    if not np.allclose(M, np.eye(4)):
        sc = np.cbrt(abs(np.linalg.det(M[:3, :3])))
        R = M[:3, :3] / sc
        s = s.transformed(R)
        s = splats_mod.SplatSet(s.positions_N3 * sc + M[:3, 3], s.rotations_N4, s.scales_N3 * sc, s.opacities_N,
                                s.sh_NK3, s.meta)
    return s.checked(obj.name)


MERGED_NAME = "Photo splats (merged)"


def import_photo_splats(files: list[tuple[str, str]], collection_name: str = "MACE photo splats",
                        upright: bool = True, merged: str | None = None) -> bpy.types.Collection | None:
    """Each localized photo's splats (``jobs.photo_splats``: name, file) as one object, "<photo> splats", in
    a new collection; or, given ``merged`` (``jobs.merged_photo_splats``), that one file as one object,
    "Photo splats (merged)", naming the photos in it. Linked to the scene only once every file is read (an
    unreadable one raises, naming it, and adds nothing: ``world_bpy.staged_collection``). None when there
    are none."""
    if not files:
        return None
    parts = [(MERGED_NAME, merged, ", ".join(name for name, _ in files))] if merged else [
        (f"{name} splats", path, name) for name, path in files]
    with world_bpy.staged_collection(collection_name) as coll:
        for obj_name, path, photos in parts:
            s, _ = io.read_splats(path)
            obj = import_splats(s, obj_name, collection=coll, upright=upright)
            obj["mace_photo"] = photos  # the camera(s) it was splatted from
    return coll
