"""Operators of the "Localize & Splat" panel: thin wrappers over ``jobs``, ``cameras_bpy``, ``splats_bpy``
and the ``export/`` formats. Long work (localization) runs as an engine subprocess polled by a modal
timer, so Blender stays responsive and Cancel can stop it."""
from __future__ import annotations

import os

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import cameras_bpy, jobs, splats_bpy, world_bpy
from .assets import io
from .preferences import ADDON_ID

_RUNNING: dict = {}  # the one background job: {"job", "out", "timer"}
_MAP_INFO: dict = {}  # the one background `mace info` for the Map field: {"job", "scene"}
MAP_INFO_POLL_S = 0.2


def _python(context) -> str:
    return bpy.path.abspath(context.preferences.addons[ADDON_ID].preferences.engine_python)


def _map_path_changed(props, context) -> None:
    """A new map was picked: its summary is read by the engine in the background (``mace info --json``
    loads torch, a few seconds), so the panel says "reading" and stays responsive."""
    stop_map_info()
    path = bpy.path.abspath(props.map_path)
    props.map_summary, props.map_summary_error = "", False
    if not path:
        return
    if not os.path.isfile(path):
        props.map_summary, props.map_summary_error = f"no file at {path}", True
        return
    python = _python(context)
    if not python:
        props.map_summary, props.map_summary_error = "engine Python is not set (add-on preferences)", True
        return
    try:
        job = jobs.start_map_info(python, path)
    except OSError as e:
        props.map_summary, props.map_summary_error = f"engine not started: {e}", True
        return
    _MAP_INFO.update(job=job, scene=props.id_data.name)
    props.map_summary = "reading the map..."
    if not bpy.app.timers.is_registered(poll_map_info):
        bpy.app.timers.register(poll_map_info, first_interval=MAP_INFO_POLL_S)


def _upright_changed(props, context) -> None:
    world_bpy.set_upright(props.upright, props.id_data)  # id_data: the scene whose panel was switched


def poll_map_info() -> float | None:
    """The timer behind the Map summary: once ``mace info`` is done, its lines go into the scene's
    properties (or the engine's error); returns the next interval, or None when there is nothing to wait for."""
    job = _MAP_INFO.get("job")
    if job is None:
        return None
    state = job.poll()
    if state == "running":
        return MAP_INFO_POLL_S
    scene = bpy.data.scenes.get(_MAP_INFO["scene"])
    _MAP_INFO.clear()
    if scene is not None:
        props = scene.mace
        try:
            props.map_summary, props.map_summary_error = "\n".join(jobs.summary_lines(jobs.map_info(job, state))), False
        except (RuntimeError, KeyError) as e:  # KeyError: an older engine's summary lacks a field
            props.map_summary, props.map_summary_error = f"map not read: {e}", True
    for window in getattr(bpy.context.window_manager, "windows", []):  # the panel shows the new lines now
        for area in (window.screen.areas if window.screen else []):
            area.tag_redraw()
    return None


def stop_map_info() -> None:
    """Cancel a running ``mace info`` (a new map was picked, or the add-on is disabled)."""
    job = _MAP_INFO.get("job")
    _MAP_INFO.clear()
    if job is not None:
        job.cancel()
    if bpy.app.timers.is_registered(poll_map_info):
        bpy.app.timers.unregister(poll_map_info)


class MACE_OT_show_mapping_cameras(bpy.types.Operator):
    """Add the map's mapping cameras as a collection of frusta"""

    bl_idname = "mace.show_mapping_cameras"
    bl_label = "Show Mapping Cameras"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = context.scene.mace
        try:
            recs, up = jobs.map_cameras(_python(context), bpy.path.abspath(props.map_path))
        except (RuntimeError, OSError, ValueError) as e:
            self.report({"ERROR"}, f"mapping cameras: {e}")
            return {"CANCELLED"}
        coll, _ = cameras_bpy.add_cameras(recs, "MACE mapping cameras", up=up, upright=props.upright)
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
        head = bpy.path.abspath(props.splat_head) or None
        polish = head is not None and props.photo_splats == "MERGED"  # the polish fits merged.ply only
        try:
            job, out = jobs.start_localize(_python(context), bpy.path.abspath(props.map_path), images,
                                           focal=props.focal if not props.intrinsics_path else None,
                                           intrinsics=bpy.path.abspath(props.intrinsics_path) or None,
                                           fallback=props.fallback,
                                           splat_head=head,
                                           polish_minutes=props.polish_minutes if polish else 0.0)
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
        if job.task and job.task != "localize":  # the engine's later stages: "merge photo splats", "polish merged.ply"
            props.status = job.task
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
        recs, images, up = jobs.read_localized(out)
        _, rejected = cameras_bpy.add_cameras(recs, "MACE queries", images, up=up, upright=props.upright)
        splatted = jobs.photo_splats(out)
        merged = jobs.merged_photo_splats(out) if props.photo_splats == "MERGED" else None
        try:
            splats_bpy.import_photo_splats(splatted, upright=props.upright, merged=merged)
        except (ValueError, OSError) as e:  # AssetError names the file; the cameras stay
            self.report({"ERROR"}, f"photo splats not imported: {e}")
        polished = jobs.photo_polish(out) if merged else None
        props.status = f"{len(recs) - len(rejected)} localized, {len(rejected)} rejected" + (
            f", {len(splatted)} splatted" if splatted else "") + (f", {jobs.polish_line(polished)}" if polished else "")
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
        upright = context.scene.mace.upright
        obj = splats_bpy.import_splats(s, bpy.path.display_name_from_filepath(self.filepath), cameras=cams,
                                       upright=upright)
        if cams:
            cameras_bpy.add_cameras(cams, "MACE splat cameras", upright=upright)
        self.report({"INFO"}, f"{len(s)} Gaussians, {len(cams)} camera(s)")
        context.view_layer.objects.active = obj
        return {"FINISHED"}


def scene_cameras() -> list:
    """The localized query cameras, in the engine world."""
    bpy.context.view_layer.update()  # children's world matrices follow a MACE World moved by a script
    return [cameras_bpy.record_from_camera(o) for c in bpy.data.collections if c.name.startswith("MACE queries")
            for o in c.objects if o.type == "CAMERA"]


def scene_splats():
    """Every splat object of the scene as one set, in the engine world (None: there is none)."""
    bpy.context.view_layer.update()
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
    map_path: bpy.props.StringProperty(name="Map", subtype="FILE_PATH", description=".mace map file",
                                       update=_map_path_changed)
    map_summary: bpy.props.StringProperty(default="", description="the map's summary, one line per row")
    map_summary_error: bpy.props.BoolProperty(default=False)
    upright: bpy.props.BoolProperty(name="Upright", default=True, update=_upright_changed,
                                    description="stand the capture upright: the first import makes an empty "
                                                "'MACE World' that turns the map's up axis to Blender's +Z and "
                                                "holds every camera and splat; exports stay in the engine's world")
    focal: bpy.props.FloatProperty(name="Focal (px)", default=0.0, min=0.0,
                                   description="focal length of the photos in pixels (0: the K file, or each photo's EXIF)")
    intrinsics_path: bpy.props.StringProperty(name="K file", subtype="FILE_PATH",
                                              description="3x3 intrinsics file (OpenCV convention), optional")
    fallback: bpy.props.IntProperty(name="Fallback experts", default=0, min=0, max=16,
                                    description="when the gate's expert does not localize a photo, this many more "
                                                "experts (in the gate's order) try it; 0: one expert per photo")
    splat_head: bpy.props.StringProperty(name="Splat head", subtype="FILE_PATH",
                                         description="also turn each localized photo into Gaussian splats with "
                                                     "this head (mace splat's gaussian_head.pt); empty: cameras only")
    photo_splats: bpy.props.EnumProperty(
        name="Photo splats", default="MERGED",
        items=[("MERGED", "Merged", "one object holding every photo's splats, one Gaussian where photos overlap "
                                    "(the engine's merged.ply: lighter to view and export)"),
               ("EACH", "Each photo", "one object per photo, \"<photo> splats\", to hide or delete one by one")],
        description="how the photos' splats come into the scene")
    polish_minutes: bpy.props.FloatProperty(
        name="Polish (min)", default=0.0, min=0.0, soft_max=30.0, precision=1,
        description="then optimise the merged splats against the photos at their localized poses for this many "
                    "minutes (sharper where photos overlap: on 2 CPU cores about 1.3 dB in 2 minutes for 4 photos); "
                    "0: as merged, in a fraction of a second a photo")
    running: bpy.props.BoolProperty(default=False)
    cancel_requested: bpy.props.BoolProperty(default=False)
    progress: bpy.props.FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    status: bpy.props.StringProperty(default="")
    rejected: bpy.props.StringProperty(default="")


CLASSES = [MACE_SceneProps, MACE_OT_show_mapping_cameras, MACE_OT_import_queries, MACE_OT_cancel,
           MACE_OT_import_splats, MACE_OT_export]
