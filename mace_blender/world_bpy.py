"""Where the engine's world sits in Blender: one empty per scene, "MACE World".

A capture keeps its own world in the engine (COLMAP's, ARKit's, Strecha's), whose up axis may be any signed
axis (``+z`` for the synthetic towns and instant-ngp, ``-z`` for Strecha, ``-y`` for many COLMAP worlds);
Blender is Z-up. So the add-on parents every camera and splat object it makes to the scene's MACE World
empty, whose rotation takes the capture's up axis to Blender's +Z (``conventions.z_up_rotation``), and keeps
each object's own transform (``matrix_basis``) in the engine world: a camera's is ``c2w @ diag(1, -1, -1, 1)``.
Moving, turning or scaling the empty places the whole capture in a Blender scene; exports undo it
(:func:`engine_matrix`), so files stay in the engine's world whatever was done to it.

With "Upright" off there is no empty and objects stand in Blender's world as in the engine's (the capture
lying as its up axis says); switching it on or off moves the scene's MACE objects under the empty or out of
it, keeping their engine-world transforms (off forgets where the empty had placed them).
"""
from __future__ import annotations

import contextlib

import bpy
import numpy as np
from mathutils import Matrix

from .assets import conventions

WORLD_NAME = "MACE World"
_PROP = "mace_world"  # the custom property marking the empty (its name may be changed by the user)


def world_object(scene=None) -> bpy.types.Object | None:
    """The scene's MACE World empty, or None."""
    scene = scene or bpy.context.scene
    return next((o for o in scene.objects if o.get(_PROP)), None)


def ensure_world(up: str | None, upright: bool = True, scene=None) -> bpy.types.Object | None:
    """The scene's MACE World; made now (rotation from ``up``, None: ``+z``) when there is none and
    ``upright`` is on. None: no empty, objects stand in Blender's world as they are in the engine's."""
    scene = scene or bpy.context.scene
    world = world_object(scene)
    if world is not None or not upright:
        return world
    up = up if up in conventions.UP_AXES else "+z"
    world = bpy.data.objects.new(WORLD_NAME, None)
    world.empty_display_type = "ARROWS"
    M = np.eye(4)
    M[:3, :3] = conventions.z_up_rotation(up)
    world.matrix_world = Matrix(M.tolist())
    world[_PROP] = True
    world["mace_up"] = up  # the engine world's up axis, which this empty turns to Blender's +Z
    scene.collection.objects.link(world)
    for obj in [o for o in scene.objects if _is_mace(o) and o.parent is None]:
        place(obj, np.array(obj.matrix_world, dtype=np.float64), world)  # made before the empty: engine world
    return world


def set_upright(upright: bool, scene=None) -> None:
    """The panel's "Upright" switched: on, the MACE objects already in the scene move under a new MACE
    World (up axis: the splats' recorded one, else the one the cameras imply, else -y; no MACE objects: the
    next import makes it); off, they leave it for Blender's world at their engine-world transforms, and it
    is removed."""
    scene = scene or bpy.context.scene
    world = world_object(scene)
    if not upright:
        if world is not None:
            bpy.context.view_layer.update()  # the children's world matrices follow the empty's last move
            for obj in list(world.children):
                M = engine_matrix(obj)
                obj.parent = None
                obj.matrix_world = Matrix(M.tolist())
            bpy.data.objects.remove(world)
        return
    if world is not None:
        return
    objs = [o for o in scene.objects if _is_mace(o)]
    ups = [o.get("mace_up") for o in objs if o.get("mace_splats") and o.get("mace_up") in conventions.UP_AXES]
    c2w = [np.array(o.matrix_world, dtype=np.float64) @ conventions.CV_TO_GL_44 for o in objs if o.type == "CAMERA"]
    if objs:  # the rule of the imports: recorded, else the cameras', else -y
        ensure_world(ups[0] if ups else conventions.estimate_up(np.stack(c2w)) if c2w else "-y", True, scene)


def _is_mace(obj) -> bool:
    """A camera or splat object the add-on made (they carry its custom properties)."""
    return bool(obj.get("mace_splats")) or obj.get("mace_status") is not None


def place(obj: bpy.types.Object, M_engine_44: "np.ndarray | Matrix", world: bpy.types.Object | None) -> None:
    """Put ``obj`` at ``M_engine_44`` (its matrix in the engine world): a child of ``world`` with that as
    its own transform, or (no world) straight into Blender's world."""
    M = Matrix(np.asarray(M_engine_44, dtype=np.float64).tolist())
    if world is None:
        obj.matrix_world = M
        return
    obj.parent = world
    obj.matrix_parent_inverse = Matrix.Identity(4)
    obj.matrix_world = world.matrix_world @ M  # sets matrix_basis = M, and matrix_world is current at once


def engine_matrix(obj: bpy.types.Object) -> np.ndarray:
    """``obj``'s matrix in the engine world (4x4): its Blender world matrix with the scene's MACE World
    undone (for any object, a child of the empty or not); its world matrix where there is no empty."""
    world = next((p for p in _parents(obj) if p.get(_PROP)), None) or world_object()
    M = np.array(obj.matrix_world, dtype=np.float64)
    if world is None:
        return M
    return np.linalg.inv(np.array(world.matrix_world, dtype=np.float64)) @ M


def _parents(obj):
    while obj.parent is not None:
        obj = obj.parent
        yield obj


@contextlib.contextmanager
def staged_collection(name: str, scene=None):
    """A new collection to fill, linked to the scene only once the block completes; on an error its objects,
    itself and a MACE World made meanwhile are removed, so the scene is as it was."""
    scene = scene or bpy.context.scene
    existing = world_object(scene)
    coll = bpy.data.collections.new(name)
    try:
        yield coll
    except Exception:
        for obj in list(coll.objects):
            bpy.data.objects.remove(obj)
        bpy.data.collections.remove(coll)
        made = world_object(scene)
        if made is not None and existing is None:
            bpy.data.objects.remove(made)
        raise
    scene.collection.children.link(coll)
