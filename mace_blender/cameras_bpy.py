"""Localized photos as Blender cameras.

Engine camera-to-world ``c2w`` has OpenCV axes (x right, y down, z forward); a Blender camera looks down
its local -Z with +Y up, so a camera's own transform is ``c2w @ diag(1, -1, -1, 1)`` in the engine world,
which the scene's "MACE World" empty (its parent, ``world_bpy``) stands upright in Blender's; without the
empty ("Upright" off) that is its ``matrix_world``. Intrinsics: sensor 36 mm wide (fit horizontal),
``lens = fx * 36 / W``, principal point through ``shift_x/y`` (in units of the larger image side), fx != fy
through the pixel aspect stored on the camera (applied to the scene when looking through it)."""
from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from . import world_bpy
from .assets import cameras as cams_mod
from .assets import conventions

SENSOR_MM = 36.0
STATUS_COLORS = {"localized": (0.1, 0.8, 0.2, 1.0), "not localized": (0.9, 0.15, 0.1, 1.0)}


def matrix_world_from_c2w(c2w_44: np.ndarray) -> Matrix:
    """Engine camera-to-world (OpenCV axes) -> a Blender camera's matrix in the same world."""
    return Matrix((np.asarray(c2w_44, dtype=np.float64) @ conventions.CV_TO_GL_44).tolist())


def c2w_from_matrix_world(M: Matrix) -> np.ndarray:
    return np.array(M, dtype=np.float64) @ conventions.CV_TO_GL_44


def make_camera(rec: "cams_mod.CameraRecord", collection, image_path: str | None = None,
                world: bpy.types.Object | None = None) -> bpy.types.Object:
    """One camera object at ``rec``'s pose (a child of ``world``, the MACE World empty, when given) with its
    intrinsics, photo as background, custom properties."""
    W, H, K = rec.width, rec.height, np.asarray(rec.K_33, dtype=np.float64)
    data = bpy.data.cameras.new(rec.name)
    data.sensor_fit = "HORIZONTAL"
    data.sensor_width = SENSOR_MM
    data.lens = float(K[0, 0] * SENSOR_MM / W)
    side = max(W, H)
    data.shift_x = float(-(K[0, 2] - (W - 1) / 2) / side)
    data.shift_y = float((K[1, 2] - (H - 1) / 2) / side)
    data.display_size = 0.5
    if image_path:
        try:
            img = bpy.data.images.load(image_path, check_existing=True)
            bg = data.background_images.new()
            bg.image = img
            bg.alpha = 0.8
            data.show_background_images = True
        except RuntimeError:
            pass  # unreadable photo: the camera still stands, without a background
    obj = bpy.data.objects.new(rec.name, data)
    world_bpy.place(obj, matrix_world_from_c2w(rec.c2w_44), world)
    obj["mace_status"] = rec.status
    obj["mace_inliers"] = int(rec.inliers)
    obj["mace_expert"] = -1 if rec.expert is None else int(rec.expert)
    obj["mace_K"] = K.reshape(-1).tolist()
    obj["mace_size"] = [int(W), int(H)]
    obj["mace_pixel_aspect"] = float(K[1, 1] / K[0, 0])
    obj.color = STATUS_COLORS.get(rec.status, (0.8, 0.8, 0.8, 1.0))
    collection.objects.link(obj)
    return obj


def record_from_camera(obj: bpy.types.Object) -> "cams_mod.CameraRecord":
    """Back to the engine's camera (exports): the pose in the engine world (the MACE World empty undone), the
    stored K when there is one, else from lens and shift."""
    W, H = (obj.get("mace_size") or [bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y])[:2]
    if obj.get("mace_K") is not None:
        K = np.array(obj["mace_K"], dtype=np.float64).reshape(3, 3)
    else:
        d = obj.data
        f = d.lens / d.sensor_width * W
        side = max(W, H)
        K = np.array([[f, 0, (W - 1) / 2 - d.shift_x * side], [0, f, (H - 1) / 2 + d.shift_y * side], [0, 0, 1]])
    exp = obj.get("mace_expert", -1)
    c2w = c2w_from_matrix_world(world_bpy.engine_matrix(obj))
    return cams_mod.CameraRecord(obj.name, K, int(W), int(H), c2w,
                                 status=str(obj.get("mace_status", "localized")), inliers=int(obj.get("mace_inliers", 0)),
                                 expert=None if exp < 0 else int(exp))


def use_camera(scene, obj: bpy.types.Object) -> None:
    """Make ``obj`` the scene camera with its photo's resolution and pixel aspect (looking through it
    matches the photo)."""
    W, H = obj["mace_size"]
    scene.camera = obj
    scene.render.resolution_x, scene.render.resolution_y = int(W), int(H)
    scene.render.resolution_percentage = 100
    a = float(obj.get("mace_pixel_aspect", 1.0))
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = (1.0, a) if a >= 1 else (1 / a, 1.0)


def add_cameras(records, collection_name: str, images: dict | None = None, up: str | None = None,
                upright: bool = True) -> tuple[bpy.types.Collection, list[str]]:
    """Localized records become cameras in a new collection (linked to the scene only once complete, so
    an error never leaves a half-built collection); returns it and the names of the rejected photos.
    The cameras are children of the scene's MACE World (``world_bpy``): the one there is, else with
    ``upright`` a new one standing ``up`` (the engine world's up axis; None or not an axis: the one the
    cameras imply) at Blender's +Z."""
    posed = [r.c2w_44 for r in records if r.localized]
    if up not in conventions.UP_AXES and posed:
        up = conventions.estimate_up(np.stack(posed))
    rejected = []
    with world_bpy.staged_collection(collection_name) as coll:
        world = world_bpy.ensure_world(up, upright) if posed else world_bpy.world_object()
        for rec in records:
            if not rec.localized:
                rejected.append(rec.name)
                continue
            make_camera(rec, coll, (images or {}).get(rec.name), world)
        coll["mace_rejected"] = rejected
    return coll, rejected
