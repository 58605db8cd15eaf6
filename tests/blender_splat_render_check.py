"""Run in a fresh Python with bpy >= 5.3 (see test_blender_extension.py): import two splats through the
installed extension as a native GAUSSIAN_SPLAT point cloud (under a turned MACE World), render them with
Cycles, print the colour at each splat and in an empty corner. argv: zip, work dir."""
import importlib
import json
import sys
from pathlib import Path

import bpy
import numpy as np

zip_path, work = sys.argv[1], Path(sys.argv[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
base = "bl_ext.user_default.mace_localize_splat"
splats_bpy = importlib.import_module(base + ".mace_blender.splats_bpy")
sp = importlib.import_module(base + ".export.splats")
sh = importlib.import_module(base + ".export.sh")
cameras_bpy = importlib.import_module(base + ".mace_blender.cameras_bpy")
cams = importlib.import_module(base + ".export.cameras")

# Two round splats 5 m in front of a camera at the origin looking along +y of a z-up world, 1 m left / right,
# given in a y-down engine world (turned by R): the MACE World empty stands them upright again, and Cycles
# renders the point cloud through its parent's transform.
conv = importlib.import_module(base + ".export.conventions")
R = conv.z_up_rotation("-y").T  # z-up world -> the engine's (up -y)
T = np.eye(4)
T[:3, :3] = R
rgb = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
s = sp.SplatSet(np.array([[-1.0, 5.0, 0.0], [1.0, 5.0, 0.0]]) @ R.T, np.tile([1.0, 0, 0, 0], (2, 1)),
                np.full((2, 3), 0.3), np.array([0.99, 0.99]), ((rgb - 0.5) / sh.C0)[:, None, :], {"up": "-y"})
scene = bpy.context.scene
obj = splats_bpy.import_splats(s, "splats")
c2w = np.eye(4)
c2w[:3, 0], c2w[:3, 1], c2w[:3, 2] = [1, 0, 0], [0, 0, -1], [0, 1, 0]  # OpenCV camera: x right, y down, z forward
W, H = 64, 48
K = np.array([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]])
coll, _ = cameras_bpy.add_cameras([cams.CameraRecord("cam", K, W, H, T @ c2w)], "cams", {}, up="-y")
cameras_bpy.use_camera(scene, coll.objects[0])
world = bpy.data.worlds.new("black")
world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
scene.world = world
scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = 16
scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = W, H, 100
scene.view_settings.view_transform = "Standard"
scene.render.image_settings.file_format = "PNG"
scene.render.filepath = str(work / "native_splats_cycles.png")
bpy.ops.render.render(write_still=True)
img = bpy.data.images.load(scene.render.filepath)
px = np.array(img.pixels[:], dtype=np.float32).reshape(H, W, 4)[::-1]  # Blender stores bottom row first
u_left, u_right, v = int(round(K[0, 2] - 50.0 / 5.0)), int(round(K[0, 2] + 50.0 / 5.0)), int(round(K[1, 2]))
out = {"left": px[v, u_left, :3].tolist(), "right": px[v, u_right, :3].tolist(), "corner": px[2, 2, :3].tolist(),
       "data_type": obj.data.type, "parent": obj.parent and obj.parent.get("mace_up")}
print("@@RESULT " + json.dumps(out))
