"""Run in a fresh Python with bpy (see test_blender_extension.py): the installed extension's code paths on
real files. argv: zip, engine python, map, work dir (with known.ply, poses.json, photos/), Gaussian head
(`mace splat`'s folder). Prints one JSON line with what it measured."""
import json
import sys
import time
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Matrix, Vector

zip_path, engine_python, map_path, work, head = sys.argv[1], sys.argv[2], sys.argv[3], Path(sys.argv[4]), sys.argv[5]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
base = "bl_ext.user_default.mace_localize_splat"
prefs = bpy.context.preferences.addons[base].preferences
prefs.engine_python = engine_python
import importlib

cameras_bpy = importlib.import_module(base + ".mace_blender.cameras_bpy")
splats_bpy = importlib.import_module(base + ".mace_blender.splats_bpy")
jobs = importlib.import_module(base + ".mace_blender.jobs")
io = importlib.import_module(base + ".export.io")
conv = importlib.import_module(base + ".export.conventions")
out = {}
scene = bpy.context.scene

# splats: operator import, attributes intact
t = time.perf_counter()
assert bpy.ops.mace.import_splats(filepath=str(work / "known.ply")) == {"FINISHED"}
out["import_s"] = time.perf_counter() - t
obj = next(o for o in scene.objects if o.get("mace_splats"))
s0, _ = io.read_splats(work / "known.ply")
s1 = splats_bpy.splats_from_object(obj)
out["splat_max_diff"] = max(float(np.abs(a - b).max()) for a, b in [(s0.positions_N3, s1.positions_N3),
                            (s0.rotations_N4, s1.rotations_N4), (s0.scales_N3, s1.scales_N3),
                            (s0.opacities_N, s1.opacities_N), (s0.sh_NK3, s1.sh_NK3)])
out["splat_count"] = len(s1)
out["splat_data"] = [obj.type, getattr(obj.data, "type", None) if obj.type == "POINTCLOUD" else None]

# query cameras from a poses.json: pose and projection
recs, images, _ = jobs.read_localized(str(work / "poses.json"))
coll, rejected = cameras_bpy.add_cameras(recs, "MACE queries", images)
out["rejected"] = rejected
cam = coll.objects[0]
rec = next(r for r in recs if r.localized)
out["pose_max_diff"] = float(np.abs(np.array(cam.matrix_world) - rec.c2w_44 @ conv.CV_TO_GL_44).max())
cameras_bpy.use_camera(scene, cam)
X = np.array(json.loads((work / "point.json").read_text())["X"])
ndc = world_to_camera_view(scene, cam, Vector(X.tolist()))
W, H = rec.width, rec.height
u_blender = np.array([ndc.x * W - 0.5, (1 - ndc.y) * H - 0.5])  # Blender NDC (bottom-left origin) -> OpenCV pixels
u_engine, _ = conv.project_points(rec.K_33, rec.c2w_44, X[None])
out["pixel_diff"] = float(np.abs(u_blender - u_engine[0]).max())
out["custom_props"] = {k: cam[k] for k in ("mace_status", "mace_inliers", "mace_expert")}
out["background"] = bool(cam.data.background_images) and cam.data.show_background_images

# export operator -> re-read equal
for fmt in ("glb", "usdz", "ply"):
    path = work / f"export.{fmt}"
    assert bpy.ops.mace.export(filepath=str(path)) == {"FINISHED"}
    s2, cams2 = io.read_splats(path)
    out[f"export_{fmt}_diff"] = float(np.abs(s2.positions_N3 - s0.positions_N3).max())
    out[f"export_{fmt}_cameras"] = len(cams2)

# the localization job the modal operator polls, with the real engine and map
photos = sorted(str(p) for p in (work / "photos").iterdir())
job, poses = jobs.start_localize(engine_python, map_path, photos, focal=114.3, fallback=1, splat_head=head)
ticks = 0
while job.poll() == "running":
    ticks += 1  # the "UI" keeps running while the engine works
    time.sleep(0.05)
out["localize_state"] = job.poll()
out["localize_ticks"] = ticks
out["localize_progress"] = job.fraction
r2, _, out["localized_up"] = jobs.read_localized(poses)
out["localized"] = sum(r.localized for r in r2)
out["queried"] = len(r2)
out["experts_run"] = sorted({f["experts_run"] for f in json.loads(Path(poses).read_text())["frames"]})
# each localized photo turned into splats by the head: one object per photo, under the MACE World, as the
# operator imports them; Export then holds them with the rest
photo_coll = splats_bpy.import_photo_splats(jobs.photo_splats(poses))
out["photo_splats"] = sorted((o.get("mace_photo"), len(splats_bpy.splats_from_object(o)), o.parent.name)
                             for o in photo_coll.objects)
assert bpy.ops.mace.export(filepath=str(work / "with_photos.ply")) == {"FINISHED"}
out["export_with_photo_splats"] = len(io.read_splats(work / "with_photos.ply")[0])
# the panel's default, Merged: one object from the engine's merged.ply instead of one per photo
merged_path = jobs.merged_photo_splats(poses)
for o in list(photo_coll.objects):
    bpy.data.objects.remove(o)
bpy.data.collections.remove(photo_coll)
merged_coll = splats_bpy.import_photo_splats(jobs.photo_splats(poses), merged=merged_path)
out["photo_splats_merged"] = [(o.name, o.get("mace_photo"), len(splats_bpy.splats_from_object(o)), o.parent.name)
                              for o in merged_coll.objects]
out["merged_file_gaussians"] = [Path(merged_path).name, len(io.read_splats(merged_path)[0]),
                                json.loads(Path(poses).read_text())["merged_gaussians"]]
assert bpy.ops.mace.export(filepath=str(work / "with_merged.ply")) == {"FINISHED"}
out["export_with_merged_splats"] = len(io.read_splats(work / "with_merged.ply")[0])
out["photo_splats_default"] = bpy.context.scene.mace.photo_splats
# the panel's Polish defaults to 0: merged.ply as merged, and poses.json says it was not polished
out["polish_default"] = [bpy.context.scene.mace.polish_minutes, jobs.photo_polish(poses)]
try:
    jobs.start_localize(engine_python, map_path, photos, focal=114.3, polish_minutes=1.0)
    out["polish_without_head"] = "started"
except ValueError as e:
    out["polish_without_head"] = str(e)
jobs.discard_output(poses)
out["temp_output_removed"] = not Path(poses).parent.exists()
kept = work / "kept" / "poses.json"
kept.parent.mkdir()
kept.write_text("{}")
jobs.discard_output(str(kept))  # a path the caller chose is never removed
out["chosen_output_kept"] = kept.exists()

# cancel: the subprocess dies, no collection is added, no poses.json appears
n_coll = len(bpy.data.collections)
job, poses = jobs.start_localize(engine_python, map_path, photos * 20, focal=114.3)
time.sleep(1.0)
job.cancel()
out["cancel_state"] = job.poll()
out["cancel_returncode"] = job.proc.returncode
out["cancel_left_output"] = Path(poses).exists()
jobs.discard_output(poses)
out["collections_unchanged"] = len(bpy.data.collections) == n_coll

# the Map field's summary: picking a map starts `mace info` in the background; the timer's function fills it in
ops = importlib.import_module(base + ".mace_blender.operators")


def summary_after_timer(path: str) -> tuple[str, list[str], bool, bool]:
    """(what the panel says at once, its lines once the timer is done, error flag, the timer stopped)."""
    scene.mace.map_path = path
    at_once = scene.mace.map_summary
    deadline = time.time() + 120
    while ops.poll_map_info() is not None and time.time() < deadline:  # as Blender's timer would call it
        time.sleep(ops.MAP_INFO_POLL_S)
    return at_once, scene.mace.map_summary.splitlines(), scene.mace.map_summary_error, ops.poll_map_info() is None


out["summary_good"] = summary_after_timer(map_path)
out["summary_missing"] = summary_after_timer(str(work / "no_such.mace"))
(work / "bad.mace").write_bytes(b"not a map at all")
out["summary_bad"] = summary_after_timer(str(work / "bad.mace"))
scene.mace.map_path = map_path  # picking another map while one is read stops the first engine process
first = ops._MAP_INFO["job"]
scene.mace.map_path = str(work / "bad.mace")
out["summary_switch"] = [first.cancelled, first.proc.wait(10) != 0, ops._MAP_INFO["job"] is not first]

# mapping cameras operator
out["summary_restored"] = summary_after_timer(map_path)[1]
assert bpy.ops.mace.show_mapping_cameras() == {"FINISHED"}
out["mapping_cameras"] = len(bpy.data.collections["MACE mapping cameras"].objects)

# a Workbench picture of the scene for a person to look at
scene.render.engine = "BLENDER_WORKBENCH"
scene.render.resolution_percentage = 100
scene.render.filepath = str(work / "scene_workbench.png")
bpy.ops.render.render(write_still=True)
out["render_written"] = (work / "scene_workbench.png").exists()
bpy.ops.wm.save_as_mainfile(filepath=str(work / "scene.blend"))

# Upright: a capture whose world is y-down (the tiny scene's objects turned by R, up -y) stands upright in
# Blender under the MACE World empty, and exports stay in that y-down world, wherever the empty is moved.
for o in list(bpy.data.objects):
    bpy.data.objects.remove(o)
# a photo's splat file that cannot be read: nothing is added, not even the MACE World the first one made
n_coll = len(bpy.data.collections)
try:
    splats_bpy.import_photo_splats([("a.png", str(work / "known.ply")), ("b.png", str(work / "missing.ply"))])
    out["photo_splats_failure"] = "no error"
except Exception as e:
    out["photo_splats_failure"] = [str(work / "missing.ply") in str(e), len(bpy.data.objects),
                                   len(bpy.data.collections) == n_coll]
R = conv.z_up_rotation("-y").T  # Blender / tiny world (z up) -> the capture's (y down)
T = np.eye(4)
T[:3, :3] = R
sp = importlib.import_module(base + ".export.splats")
cams_mod = importlib.import_module(base + ".export.cameras")
s_y = s0.transformed(R)
io.write_splats(work / "ydown.ply", sp.SplatSet(s_y.positions_N3, s_y.rotations_N4, s_y.scales_N3, s_y.opacities_N,
                                                 s_y.sh_NK3, {"up": "-y", "unit": "m"}))
rec_y = cams_mod.CameraRecord("q_y.png", rec.K_33, rec.width, rec.height, T @ rec.c2w_44, inliers=50)
(work / "poses_y.json").write_text(json.dumps({"up": "-y", "frames": [rec_y.to_dict()]}))
assert bpy.ops.mace.import_splats(filepath=str(work / "ydown.ply")) == {"FINISHED"}
recs_y, images_y, up_y = jobs.read_localized(str(work / "poses_y.json"))
coll_y, _ = cameras_bpy.add_cameras(recs_y, "MACE queries", images_y, up=up_y, upright=scene.mace.upright)
world_bpy = importlib.import_module(base + ".mace_blender.world_bpy")
world = world_bpy.world_object()
splat_obj = next(o for o in scene.objects if o.get("mace_splats"))
cam_y = coll_y.objects[0]
gl = rec.c2w_44 @ conv.CV_TO_GL_44  # the camera as it stands in the z-up tiny world


def blender_splats(obj) -> np.ndarray:
    """Splat centres where Blender shows them (its world frame)."""
    M = np.array(obj.matrix_world)
    return splats_bpy._get(obj.data, "position", "FLOAT_VECTOR", 3) @ M[:3, :3].T + M[:3, 3]


def exported_diff(tag: str) -> list[float]:
    """Export GLB and PLY through the operator; how far the files are from the y-down engine world."""
    diffs = []
    for fmt in ("glb", "ply"):
        path = work / f"upright_{tag}.{fmt}"
        assert bpy.ops.mace.export(filepath=str(path)) == {"FINISHED"}
        s2, cams2 = io.read_splats(path)
        diffs.append(float(np.abs(s2.positions_N3 - s_y.positions_N3).max()))
        if fmt == "glb":
            diffs.append(float(np.abs(cams2[0].c2w_44 - rec_y.c2w_44).max()))
        else:
            diffs.append(0.0 if (s2.meta.get("up"), s2.meta.get("unit")) == ("-y", "m") else float("inf"))
    return diffs


out["upright_world"] = [world is not None and world.name, world and world.get("mace_up"),
                        splat_obj.parent == world, cam_y.parent == world, up_y]
out["upright_pose_diff"] = float(np.abs(np.array(cam_y.matrix_world) - gl).max())  # stands as in the z-up world
out["upright_camera_up_z"] = float(np.array(cam_y.matrix_world)[2, 1])  # its local +Y (up) along Blender's +Z
out["upright_splat_diff"] = float(np.abs(blender_splats(splat_obj) - s0.positions_N3).max())
out["upright_export"] = exported_diff("as_made")
world.matrix_world = Matrix.Translation((5.0, -2.0, 1.0)) @ Matrix.Rotation(0.7, 4, "Z") @ world.matrix_world
out["upright_export_moved"] = exported_diff("moved")  # the user placed the capture; the files do not move
out["upright_moved_pose_diff"] = float(np.abs(np.array(cam_y.matrix_world) - gl).max())  # (it did move in Blender)
world.location.x += 3.0  # a script moves the empty, no depsgraph update, then another photo is imported
late = cams_mod.CameraRecord("q_late.png", rec.K_33, rec.width, rec.height, T @ rec.c2w_44, inliers=50)
cameras_bpy.add_cameras([late], "MACE queries", {}, up="-y")
assert bpy.ops.mace.export(filepath=str(work / "upright_late.glb")) == {"FINISHED"}
_, late_cams = io.read_splats(work / "upright_late.glb")
out["upright_late_cameras"] = [float(np.abs(c.c2w_44 - rec_y.c2w_44).max()) for c in late_cams]
scene.mace.upright = False  # out of the empty: Blender's world = the engine's (y down), nothing lost
out["upright_off"] = [world_bpy.world_object() is None, cam_y.parent is None, splat_obj.parent is None,
                      float(np.abs(np.array(cam_y.matrix_world) - rec_y.c2w_44 @ conv.CV_TO_GL_44).max())]
out["upright_off_export"] = exported_diff("off")
scene.mace.upright = True  # back under a new empty, upright by the splats' recorded axis
bpy.context.view_layer.update()
out["upright_on_again"] = [world_bpy.world_object().get("mace_up"), cam_y.parent == world_bpy.world_object(),
                           float(np.abs(np.array(cam_y.matrix_world) - gl).max())]
bpy.ops.wm.save_as_mainfile(filepath=str(work / "upright.blend"))

# A .blend saved before Upright existed: MACE objects at Blender's root in the engine world (y down), no empty,
# and no "upright" value stored (so it reads as the default, on). Opened, it exports as it was; the next import
# makes the empty and adopts them, standing upright.
scene.mace.upright = False
scene.mace.property_unset("upright")
bpy.ops.wm.save_as_mainfile(filepath=str(work / "before_upright.blend"))
bpy.ops.wm.open_mainfile(filepath=str(work / "before_upright.blend"))
scene = bpy.context.scene
out["old_blend_opened"] = [world_bpy.world_object() is None, scene.mace.upright,
                           all(o.parent is None for o in scene.objects)]
out["old_blend_export"] = exported_diff("old_blend")
cameras_bpy.add_cameras([late], "MACE queries", {}, up="-y", upright=scene.mace.upright)
world = world_bpy.world_object()
bpy.context.view_layer.update()
splat_obj = next(o for o in scene.objects if o.get("mace_splats"))
old_cams = [o for o in scene.objects if o.type == "CAMERA"]
out["old_blend_adopted"] = [world is not None and world.get("mace_up"), splat_obj.parent == world,
                            len(old_cams), all(o.parent == world for o in old_cams)]
out["old_blend_upright"] = [float(np.abs(blender_splats(splat_obj) - s0.positions_N3).max()),
                            max(float(np.abs(np.array(o.matrix_world) - gl).max()) for o in old_cams)]
out["old_blend_export_adopted"] = exported_diff("old_adopted")
bpy.ops.preferences.addon_disable(module=base)
print("@@RESULT " + json.dumps(out))
