"""Render a synthetic scene spec with Blender (Cycles, CPU, headless).

Standalone bpy script: the engine runs it in a child process and never imports it.
    python render_blender.py -- SPEC.json OUT_DIR          (bpy installed as a module)
    blender -b -P render_blender.py -- SPEC.json OUT_DIR   (a Blender install)
Writes ``OUT_DIR/{train,test}/rgb/NAME.png``, ``.../depth/NAME.npy`` (float32 planar camera z in metres,
0 where a pixel sees the sky) and ``OUT_DIR/checks.json``: for a few frames, points hit by Blender's own
ray cast through given pixels, and Blender's own projection of them, so the engine can verify its
camera conventions against Blender's. Progress: one ``@@MACE {"done": i, "total": n}`` line per frame.
Frames whose depth file OUT_DIR already holds are skipped (a resumed render): the depth is written last,
through a temporary file and a rename, so its presence means both files are whole.
"""
import glob
import json
import math
import os
import sys
import time

import bpy
import numpy as np
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Matrix, Vector

CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def progress(done, total):
    print("@@MACE " + json.dumps({"done": done, "total": total}), flush=True)


# ---------------------------------------------------------------- materials

def _node(nt, kind, **inputs):
    n = nt.nodes.new(kind)
    for k, v in inputs.items():
        n.inputs[k].default_value = v
    return n


def make_material(m):
    mat = bpy.data.materials.new(m["name"])
    mat.use_nodes = True
    nt = mat.node_tree
    bsdf = nt.nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.8
    coord = nt.nodes.new("ShaderNodeTexCoord")
    a, b = (*m["color_a"], 1.0), (*m["color_b"], 1.0)
    pattern = m["pattern"]
    if pattern in ("windows", "bricks"):
        tex = nt.nodes.new("ShaderNodeTexBrick")
        cw, ch = m["cell"] if pattern == "windows" else (0.25, 0.08)
        # The brick texture is 2-D (x along a row, y across rows): feed it (x + y, z), which runs along
        # every axis-aligned façade, scaled so one cell is cw x ch metres.
        sep = nt.nodes.new("ShaderNodeSeparateXYZ")
        along = _node(nt, "ShaderNodeMath")
        along.operation = "ADD"
        uv = nt.nodes.new("ShaderNodeCombineXYZ")
        mapping = nt.nodes.new("ShaderNodeMapping")
        mapping.inputs["Scale"].default_value = (1.0 / cw, 1.0 / ch, 1.0)
        nt.links.new(coord.outputs["Object"], sep.inputs["Vector"])
        nt.links.new(sep.outputs["X"], along.inputs[0])
        nt.links.new(sep.outputs["Y"], along.inputs[1])
        nt.links.new(along.outputs["Value"], uv.inputs["X"])
        nt.links.new(sep.outputs["Z"], uv.inputs["Y"])
        nt.links.new(uv.outputs["Vector"], mapping.inputs["Vector"])
        nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
        tex.inputs["Scale"].default_value = 1.0
        tex.inputs["Brick Width"].default_value = 1.0
        tex.inputs["Row Height"].default_value = 1.0
        tex.inputs["Mortar Size"].default_value = m["gap"] if pattern == "windows" else 0.02
        tex.offset = 0.0 if pattern == "windows" else 0.5
        tex.inputs["Color1"].default_value = b if pattern == "windows" else a
        tex.inputs["Color2"].default_value = tuple(0.8 * c for c in b) if pattern == "windows" else tuple(0.8 * c for c in a)
        tex.inputs["Mortar"].default_value = a if pattern == "windows" else (0.6, 0.6, 0.55, 1)
        color_out = tex.outputs["Color"]
    elif pattern == "checker":
        tex = _node(nt, "ShaderNodeTexChecker", Scale=1.0 / m["cell"][0] * m["scale"])
        tex.inputs["Color1"].default_value, tex.inputs["Color2"].default_value = a, b
        nt.links.new(coord.outputs["Object"], tex.inputs["Vector"])
        color_out = tex.outputs["Color"]
    else:  # a scalar texture through a two-colour ramp
        kind, output, inputs = {
            "cobbles": ("ShaderNodeTexVoronoi", "Distance", {"Scale": 2.5 * m["scale"]}),
            "stripes": ("ShaderNodeTexWave", "Fac", {"Scale": 0.6 * m["scale"], "Distortion": 0.0}),
        }.get(pattern, ("ShaderNodeTexNoise", "Fac", {"Scale": 0.8 * m["scale"], "Detail": 6.0}))
        tex = _node(nt, kind, **inputs)
        nt.links.new(coord.outputs["Object"], tex.inputs["Vector"])
        ramp = nt.nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].color, ramp.color_ramp.elements[1].color = b, a
        nt.links.new(tex.outputs[output], ramp.inputs["Fac"])
        color_out = ramp.outputs["Color"]
    # Grime at two scales (about 3 m and 0.3 m), 4-D noise seeded per material, so no two surfaces
    # share a pattern even where their object coordinates coincide.
    for scale, factor in ((0.35, m["grime"]), (3.0, 0.5 * m["grime"])):
        grime = _node(nt, "ShaderNodeTexNoise", Scale=scale, Detail=6.0)
        grime.noise_dimensions = "4D"
        grime.inputs["W"].default_value = m.get("seed", 0.0) + scale
        nt.links.new(coord.outputs["Object"], grime.inputs["Vector"])
        mix = nt.nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        mix.blend_type = "OVERLAY"
        mix.inputs["Factor"].default_value = factor
        # ShaderNodeMix has float, vector and colour sockets of the same names: pick the colour ones.
        rgba_in = [s for s in mix.inputs if s.type == "RGBA"]
        nt.links.new(color_out, rgba_in[0])
        nt.links.new(grime.outputs["Color"], rgba_in[1])
        color_out = [s for s in mix.outputs if s.type == "RGBA"][0]
    nt.links.new(color_out, bsdf.inputs["Base Color"])
    return mat


# ---------------------------------------------------------------- geometry

def box_mesh(name, size):
    sx, sy, sz = (s / 2 for s in size)
    v = [(-sx, -sy, -sz), (sx, -sy, -sz), (sx, sy, -sz), (-sx, sy, -sz),
         (-sx, -sy, sz), (sx, -sy, sz), (sx, sy, sz), (-sx, sy, sz)]
    f = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    me = bpy.data.meshes.new(name)
    me.from_pydata(v, [], f)
    me.update()
    return me


def cylinder_mesh(name, radius, height, segments=12):
    v, f = [], []
    for k in range(segments):
        a = 2 * math.pi * k / segments
        v += [(radius * math.cos(a), radius * math.sin(a), 0.0), (radius * math.cos(a), radius * math.sin(a), height)]
    for k in range(segments):
        k2 = (k + 1) % segments
        f.append((2 * k, 2 * k2, 2 * k2 + 1, 2 * k + 1))
    f.append(tuple(2 * k + 1 for k in range(segments)))
    me = bpy.data.meshes.new(name)
    me.from_pydata(v, [], f)
    me.update()
    return me


def sphere_mesh(name, radius, rings=8, segments=12):
    v = [(0, 0, radius)]
    for r in range(1, rings):
        th = math.pi * r / rings
        for k in range(segments):
            a = 2 * math.pi * k / segments
            v.append((radius * math.sin(th) * math.cos(a), radius * math.sin(th) * math.sin(a), radius * math.cos(th)))
    v.append((0, 0, -radius))
    f = [(0, 1 + k, 1 + (k + 1) % segments) for k in range(segments)]
    for r in range(rings - 2):
        o = 1 + r * segments
        f += [(o + k, o + segments + k, o + segments + (k + 1) % segments, o + (k + 1) % segments) for k in range(segments)]
    last = len(v) - 1
    o = 1 + (rings - 2) * segments
    f += [(o + (k + 1) % segments, o + k, last) for k in range(segments)]
    me = bpy.data.meshes.new(name)
    me.from_pydata(v, [], f)
    me.update()
    return me


def add_object(name, mesh, material, location, yaw=0.0):
    ob = bpy.data.objects.new(name, mesh)
    if material is not None and not mesh.materials:
        mesh.materials.append(material)
    ob.location = location
    ob.rotation_euler = (0.0, 0.0, yaw)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def build_scene(spec):
    mats = {m["name"]: make_material(m) for m in spec["materials"]}
    asphalt = make_material({"name": "asphalt", "pattern": "noise", "color_a": [0.12, 0.12, 0.13],
                             "color_b": [0.05, 0.05, 0.06], "cell": [1, 1], "gap": 0, "grime": 0.2, "scale": 3.0})
    W, H = spec["extent_m"]
    add_object("road", box_mesh("road", (W + 40, H + 40, 0.1)), asphalt, (0, 0, -0.05))
    for d in spec["districts"]:
        for k, blk in enumerate(d.get("blocks", [])):
            x0, y0, x1, y1 = blk["rect"]
            m = 1.5  # sidewalk wider than the block
            add_object(f"sidewalk_{d['index']}_{k}", box_mesh("sw", (x1 - x0 + 2 * m, y1 - y0 + 2 * m, 0.15)),
                       mats[d["ground_material"]], ((x0 + x1) / 2, (y0 + y1) / 2, 0.075))
    for i, b in enumerate(spec["buildings"]):
        add_object(f"building_{i}", box_mesh(f"b{i}", b["size"]), mats[b["material"]], b["center"], b["yaw"])
    for i, sgn in enumerate(spec.get("signs", [])):
        add_object(f"sign_{i}", box_mesh(f"s{i}", sgn["size"]), mats[sgn["material"]], sgn["center"])
    bark = make_material({"name": "bark", "pattern": "noise", "color_a": [0.3, 0.2, 0.1], "color_b": [0.15, 0.1, 0.05],
                          "cell": [1, 1], "gap": 0, "grime": 0.1, "scale": 4})
    leaves = make_material({"name": "leaves", "pattern": "cobbles", "color_a": [0.15, 0.45, 0.1],
                            "color_b": [0.05, 0.2, 0.03], "cell": [1, 1], "gap": 0, "grime": 0.2, "scale": 2})
    for i, t in enumerate(spec["trees"]):
        x, y, z = t["position"]
        add_object(f"trunk_{i}", cylinder_mesh("trunk", 0.25, t["height"]), bark, (x, y, z))
        add_object(f"crown_{i}", sphere_mesh("crown", t["crown"]), leaves, (x, y, z + t["height"]))
    # One shared mesh and material for every lamp: identical repeated elements.
    metal = make_material({"name": "lamp", "pattern": "noise", "color_a": [0.15, 0.2, 0.18], "color_b": [0.1, 0.1, 0.1],
                           "cell": [1, 1], "gap": 0, "grime": 0.0, "scale": 5})
    pole, head = cylinder_mesh("lamp_pole", 0.1, 4.5, 8), box_mesh("lamp_head", (0.9, 0.35, 0.25))
    for i, (x, y) in enumerate(spec["lamps"]):
        add_object(f"lamp_{i}", pole, metal, (x, y, 0.0))
        add_object(f"lamphead_{i}", head, metal, (x, y, 4.6))
    sun = bpy.data.lights.new("sun", "SUN")
    sun.energy = 4.0
    sun.angle = math.radians(2)
    sun_ob = bpy.data.objects.new("sun", sun)
    sun_ob.rotation_euler = Vector(spec["sun_direction"]).to_track_quat("Z", "Y").to_euler()
    bpy.context.scene.collection.objects.link(sun_ob)
    world = bpy.data.worlds.new("sky")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.45, 0.6, 0.85, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.8
    bpy.context.scene.world = world


# ---------------------------------------------------------------- camera and render setup

def setup_render(spec, depth_dir):
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = spec["samples"]
    sc.cycles.use_denoising = True
    sc.cycles.denoising_prefilter = spec.get("denoise_prefilter", "ACCURATE")  # older specs: Cycles' default (presets.py's; no engine import here)
    sc.cycles.max_bounces = 3
    sc.cycles.seed = spec["seed"]
    sc.render.resolution_x, sc.render.resolution_y = spec["width"], spec["height"]
    sc.render.resolution_percentage = 100
    sc.render.pixel_aspect_x = sc.render.pixel_aspect_y = 1.0
    sc.render.use_persistent_data = True
    sc.render.image_settings.file_format = "PNG"
    sc.render.image_settings.color_mode = "RGB"
    sc.view_settings.view_transform = "Standard"
    sc.view_layers[0].use_pass_z = True
    cam = bpy.data.cameras.new("camera")
    cam.sensor_fit = "HORIZONTAL"
    cam.sensor_width = 36.0
    cam.clip_start, cam.clip_end = 0.05, 2000.0
    cam_ob = bpy.data.objects.new("camera", cam)
    sc.collection.objects.link(cam_ob)
    sc.camera = cam_ob
    # Depth: compositor File Output node writing the Depth pass as a float EXR.
    ng = bpy.data.node_groups.new("mace_depth", "CompositorNodeTree")
    sc.compositing_node_group = ng
    sc.render.use_compositing = True
    rl = ng.nodes.new("CompositorNodeRLayers")
    out = ng.nodes.new("CompositorNodeOutputFile")
    out.directory = depth_dir
    out.format.media_type = "IMAGE"
    out.format.file_format = "OPEN_EXR"
    out.format.color_depth = "32"
    out.file_output_items.new("FLOAT", "Depth")
    ng.links.new(rl.outputs["Depth"], out.inputs["Depth"])
    return cam_ob, out


def place_camera(cam_ob, frame, width):
    K = np.array(frame["K"])
    # Blender's focal in mm for a horizontal sensor fit: f_px = lens / sensor_width * width.
    cam_ob.data.lens = K[0, 0] * cam_ob.data.sensor_width / width
    c2w_gl = np.array(frame["c2w"]) @ CV_TO_GL
    cam_ob.matrix_world = Matrix(c2w_gl.tolist())


def read_depth(exr_path, width, height):
    img = bpy.data.images.load(exr_path)
    buf = np.empty(width * height * img.channels, dtype=np.float32)
    img.pixels.foreach_get(buf)
    bpy.data.images.remove(img)
    depth = buf.reshape(height, width, -1)[::-1, :, 0].copy()  # Blender images start at the bottom row
    depth[~np.isfinite(depth) | (depth > 1e6)] = 0.0
    return depth


def convention_checks(spec, frame, cam_ob, grid=(7, 5)):
    """Blender's ray cast through pixel centres (OpenCV convention) and Blender's projection of the hits."""
    sc = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    K = np.array(frame["K"])
    c2w = np.array(frame["c2w"])
    W, H = spec["width"], spec["height"]
    rows = []
    for u in np.linspace(0.1 * W, 0.9 * W, grid[0]).round():
        for v in np.linspace(0.1 * H, 0.9 * H, grid[1]).round():
            d = c2w[:3, :3] @ np.linalg.solve(K, [u, v, 1.0])
            hit, loc, *_ = sc.ray_cast(dg, Vector(c2w[:3, 3].tolist()), Vector((d / np.linalg.norm(d)).tolist()))
            if not hit:
                continue
            ndc = world_to_camera_view(sc, cam_ob, loc)
            rows.append({"pixel": [float(u), float(v)], "hit": list(loc), "blender_view": list(ndc)})
    return {"name": frame["name"], "split": frame["split"], "samples": rows}


def render_frame(fr, split_dir, depth_npy, depth_node, depth_tmp, spec):
    """The placed camera's PNG, then its depth into ``depth_npy`` (through a temporary file and a rename:
    the depth is written last, so its presence says the frame is whole)."""
    depth_node.file_name = fr["name"] + "_"
    bpy.context.scene.render.filepath = os.path.join(split_dir, "rgb", fr["name"] + ".png")
    bpy.ops.render.render(write_still=True)
    exr = glob.glob(os.path.join(depth_tmp, fr["name"] + "_*.exr"))
    if len(exr) != 1:
        raise RuntimeError(f"depth pass for {fr['name']} not written: {exr}")
    with open(depth_npy + ".part", "wb") as f:
        np.save(f, read_depth(exr[0], spec["width"], spec["height"]))
    os.replace(depth_npy + ".part", depth_npy)
    os.remove(exr[0])


def main(argv):
    args = argv[argv.index("--") + 1:] if "--" in argv else argv[1:]
    spec_path, out_dir = args[0], args[1]
    spec = json.load(open(spec_path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    depth_tmp = os.path.join(out_dir, "_depth_exr")
    os.makedirs(depth_tmp, exist_ok=True)
    for stale in glob.glob(os.path.join(depth_tmp, "*.exr")):  # an interrupted render's last frame
        os.remove(stale)
    t0 = time.time()
    build_scene(spec)
    cam_ob, depth_node = setup_render(spec, depth_tmp)
    checks, frames = [], spec["frames"]
    first_of_split = {}
    depth_path = lambda fr: os.path.join(out_dir, fr["split"], "depth", fr["name"] + ".npy")
    done = sum(os.path.isfile(depth_path(fr)) for fr in frames)
    progress(done, len(frames))
    for fr in frames:
        split_dir = os.path.join(out_dir, fr["split"])
        os.makedirs(os.path.join(split_dir, "rgb"), exist_ok=True)
        os.makedirs(os.path.join(split_dir, "depth"), exist_ok=True)
        place_camera(cam_ob, fr, spec["width"])
        depth_npy = depth_path(fr)
        if not os.path.isfile(depth_npy):
            render_frame(fr, split_dir, depth_npy, depth_node, depth_tmp, spec)
            done += 1
            progress(done, len(frames))
        n_seen = first_of_split.get(fr["split"], 0)
        if n_seen < 3:  # ray casts only: cheap, so a resumed render recomputes them for skipped frames
            checks.append(convention_checks(spec, fr, cam_ob))
            first_of_split[fr["split"]] = n_seen + 1
    os.rmdir(depth_tmp)
    with open(os.path.join(out_dir, "checks.json"), "w") as f:
        json.dump({"blender_version": list(bpy.app.version), "render_s": time.time() - t0,
                   "denoise_prefilter": bpy.context.scene.cycles.denoising_prefilter, "frames": checks}, f)


if __name__ == "__main__":
    main(sys.argv)
