"""Which way up a capture stands in a .blend: its splat centres, in Blender's world, drawn in their colours
from a level camera (Blender's +Z up the picture), behind the query cameras and facing the splats.

usage: python scripts/blend_look.py SCENE.blend OUT.png [--size 480x360]

For a person to look at (the tests check the same thing numerically: cameras' up along +Z). Run with a
Python that has bpy (the project's .venv). Each centre is one pixel, nearest drawn last; no splatting.
"""
from __future__ import annotations

import argparse

import bpy
import numpy as np
from PIL import Image


def splat_points(scene) -> tuple[np.ndarray, np.ndarray]:
    """(centres_N3 in Blender's world, display colours_N3) of the scene's first MACE splat object (the mesh
    display of Blender < 5.3, whose ``Col`` holds the colour)."""
    obj = next(o for o in scene.objects if o.get("mace_splats"))
    n = len(obj.data.vertices)
    co, col = np.empty(n * 3, np.float32), np.empty(n * 4, np.float32)
    obj.data.vertices.foreach_get("co", co)
    obj.data.attributes["Col"].data.foreach_get("color", col)
    M = np.array(obj.matrix_world)
    return co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3], col.reshape(-1, 4)[:, :3]


def level_view(P_N3: np.ndarray, C_N3: np.ndarray, eye_3: np.ndarray, W: int, H: int) -> np.ndarray:
    """An HxWx3 picture from ``eye_3`` looking level (forward in Blender's XY plane) at the points' median."""
    f = np.median(P_N3, axis=0) - eye_3
    f[2] = 0
    f /= np.linalg.norm(f)
    eye_3 = eye_3 - 4 * f  # step back to see the whole capture
    r = np.cross(f, [0.0, 0.0, 1.0])
    u = np.cross(r, f)
    X = P_N3 - eye_3
    z, x, y = X @ f, X @ r, X @ u
    fl = 0.8 * W
    with np.errstate(divide="ignore", invalid="ignore"):
        px, py = np.round(fl * x / z + W / 2), np.round(H / 2 - fl * y / z)
    ok = (z > 0.1) & (px >= 0) & (px < W) & (py >= 0) & (py < H)
    order = np.argsort(-z[ok])  # far first: at a repeated pixel numpy keeps the last write, the nearest
    img = np.zeros((H, W, 3))
    img[py[ok][order].astype(int), px[ok][order].astype(int)] = C_N3[ok][order]
    return img


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("blend")
    p.add_argument("out")
    p.add_argument("--size", default="480x360")
    args = p.parse_args()
    W, H = (int(v) for v in args.size.split("x"))
    bpy.ops.wm.open_mainfile(filepath=args.blend)
    scene = bpy.context.scene
    P, C = splat_points(scene)
    cams = [np.array(o.matrix_world)[:3, 3] for o in scene.objects if o.type == "CAMERA"]
    img = level_view(P, C, np.mean(cams, axis=0) if cams else P.mean(axis=0) - [0, 10, 0], W, H)
    Image.fromarray((np.clip(img, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)).save(args.out)


if __name__ == "__main__":
    main()
