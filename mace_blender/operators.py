"""Operators of the "Localize & Splat" panel: thin wrappers over ``jobs``, ``cameras_bpy``, ``splats_bpy``
and the ``export/`` formats. Long work (localization) runs as an engine subprocess polled by a modal
timer, so Blender stays responsive and Cancel can stop it."""
from __future__ import annotations

import os

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import cameras_bpy, jobs, splats_bpy
from .assets import io
from .preferences import ADDON_ID

_RUNNING: dict = {}  # the one background job: {"job", "out", "timer"}


def _python(context) -> str:
    return bpy.path.abspath(context.preferences.addons[ADDON_ID].preferences.engine_python)


class MACE_OT_show_mapping_cameras(bpy.types.Operator):
    """Add the map's mapping cameras as a collection of frusta"""

    bl_idname = "mace.show_mapping_cameras"
    bl_label = "Show Mapping Cameras"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = context.scene.mace
        try:
            recs = jobs.map_cameras(_python(context), bpy.path.abspath(props.map_path))
        except (RuntimeError, OSError, ValueError) as e:
            self.report({"ERROR"}, f"mapping cameras: {e}")
            return {"CANCELLED"}
        coll, _ = cameras_bpy.add_cameras(recs, "MACE mapping cameras")
        for obj in coll.objects:
            obj.data.display_size = 0.3
        self.report({"INFO"}, f"{len(recs)} mapping cameras")
        return {"FINISHED"}


class MACE_OT_import_queries(bpy.types.Operator, ImportHelper):
    """Localize photos with the map (in the background) and add them as cameras"""

    bl_idname = "mace.import_queries"
    bl_label = "Import Query Images"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default=jobs.photo_glob(), options={"HIDDEN"})
    files: bpy.props.CollectionProperty(type=bpy.types.OperatorFileListElement)
    directory: bpy.props.StringProperty(subtype="DIR_PATH")

    def execute(self, context):
        if _RUNNING:
            self.report({"ERROR"}, "a localization is already running")
            return {"CANCELLED"}
        props = context.scene.mace
        images = [os.path.join(self.directory, f.name) for f in self.files if f.name] or [self.filepath]
        try:
            job, out = jobs.start_localize(_python(context), bpy.path.abspath(props.map_path), images,
                                           focal=props.focal if not props.intrinsics_path else None,
                                           intrinsics=bpy.path.abspath(props.intrinsics_path) or None,
                                           fallback=props.fallback)
        except OSError as e:
            self.report({"ERROR"}, f"engine not started: {e}")
            return {"CANCELLED"}
        _RUNNING.update(job=job, out=out, timer=context.window_manager.event_timer_add(0.2, window=context.window))
        props.running, props.progress, props.status = True, 0.0, f"localizing {len(images)} photo(s)"
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        props = context.scene.mace
        job = _RUNNING["job"]
        if props.cancel_requested:
            job.cancel()
        state = job.poll()
        props.progress = job.fraction
        if state == "running":
            return {"PASS_THROUGH"}
        return self._finish(context, state)

    def _finish(self, context, state):
        props = context.scene.mace
        context.window_manager.event_timer_remove(_RUNNING["timer"])
        job, out = _RUNNING["job"], _RUNNING["out"]
        _RUNNING.clear()
        props.running, props.cancel_requested = False, False
        try:
            return self._report(context, state, job, out)
        finally:
            jobs.discard_output(out)  # the cameras are in the scene now; the temporary poses.json is not needed

    def _report(self, context, state, job, out):
        props = context.scene.mace
        if state == "cancelled":
            props.status = "cancelled"
            self.report({"WARNING"}, "localization cancelled; the scene is unchanged")
            return {"CANCELLED"}
        if state == "failed":
            props.status = job.error()
            self.report({"ERROR"}, f"localization failed: {job.error()}")
            return {"CANCELLED"}
        recs, images = jobs.read_localized(out)
        _, rejected = cameras_bpy.add_cameras(recs, "MACE queries", images)
        props.status = f"{len(recs) - len(rejected)} localized, {len(rejected)} rejected"
        props.rejected = ", ".join(rejected)
        self.report({"INFO"}, props.status)
        return {"FINISHED"}


class MACE_OT_cancel(bpy.types.Operator):
    """Stop the running localization"""

    bl_idname = "mace.cancel"
    bl_label = "Cancel"

    def execute(self, context):
        context.scene.mace.cancel_requested = True
        return {"FINISHED"}


class MACE_OT_import_splats(bpy.types.Operator, ImportHelper):
    """Import Gaussian splats (PLY, GLB/glTF, USD, .splat) with their cameras"""

    bl_idname = "mace.import_splats"
    bl_label = "Import Splats"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default="*.ply;*.glb;*.gltf;*.usd;*.usda;*.usdc;*.usdz;*.splat",
                                          options={"HIDDEN"})

    def execute(self, context):
        try:
            s, cams = io.read_splats(self.filepath)
        except (ValueError, ImportError) as e:  # AssetError, or no usable pxr for a USD file
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        obj = splats_bpy.import_splats(s, bpy.path.display_name_from_filepath(self.filepath))
        if cams:
            cameras_bpy.add_cameras(cams, "MACE splat cameras")
        self.report({"INFO"}, f"{len(s)} Gaussians, {len(cams)} camera(s)")
        context.view_layer.objects.active = obj
        return {"FINISHED"}


def scene_cameras() -> list:
    return [cameras_bpy.record_from_camera(o) for c in bpy.data.collections if c.name.startswith("MACE queries")
            for o in c.objects if o.type == "CAMERA"]


def scene_splats():
    objs = [o for o in bpy.context.scene.objects if o.get("mace_splats")]
    if not objs:
        return None
    parts = [splats_bpy.splats_from_object(o) for o in objs]
    return parts[0] if len(parts) == 1 else splats_bpy.splats_mod.concat(parts)


class MACE_OT_export(bpy.types.Operator, ExportHelper):
    """Export the scene's splats and localized cameras (PLY, GLB, glTF, USD, USDZ)"""

    bl_idname = "mace.export"
    bl_label = "Export Splats + Cameras"
    filename_ext = ".glb"
    filter_glob: bpy.props.StringProperty(default="*.ply;*.glb;*.gltf;*.usda;*.usdc;*.usdz", options={"HIDDEN"})

    def execute(self, context):
        s = scene_splats()
        if s is None:
            self.report({"ERROR"}, "no splats in the scene (Import Splats first)")
            return {"CANCELLED"}
        try:
            up = io.write_splats(self.filepath, s, scene_cameras(), up="auto")
        except (ValueError, ImportError) as e:  # AssetError, or no usable pxr for a USD file
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"wrote {self.filepath} ({len(s)} Gaussians, up {up})")
        return {"FINISHED"}


class MACE_SceneProps(bpy.types.PropertyGroup):
    map_path: bpy.props.StringProperty(name="Map", subtype="FILE_PATH", description=".mace map file")
    focal: bpy.props.FloatProperty(name="Focal (px)", default=0.0, min=0.0,
                                   description="focal length of the photos in pixels (0: the K file, or each photo's EXIF)")
    intrinsics_path: bpy.props.StringProperty(name="K file", subtype="FILE_PATH",
                                              description="3x3 intrinsics file (OpenCV convention), optional")
    fallback: bpy.props.IntProperty(name="Fallback experts", default=0, min=0, max=16,
                                    description="when the gate's expert does not localize a photo, this many more "
                                                "experts (in the gate's order) try it; 0: one expert per photo")
    running: bpy.props.BoolProperty(default=False)
    cancel_requested: bpy.props.BoolProperty(default=False)
    progress: bpy.props.FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    status: bpy.props.StringProperty(default="")
    rejected: bpy.props.StringProperty(default="")


CLASSES = [MACE_SceneProps, MACE_OT_show_mapping_cameras, MACE_OT_import_queries, MACE_OT_cancel,
           MACE_OT_import_splats, MACE_OT_export]
