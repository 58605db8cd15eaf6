"""Blender-side benchmark (real bpy): importing 1,000,000 splats and 500 query cameras through the
add-on's code. Run with the engine's venv (bpy module):  .venv/bin/python scripts/bench_blender.py [--json F]
Targets (issue "Blender extension"): 1M splats <= 15 s, 500 cameras <= 3 s."""
import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from export.cameras import CameraRecord  # noqa: E402
from export.splats import SplatSet  # noqa: E402
from mace_blender import cameras_bpy, splats_bpy  # noqa: E402
from mace_blender.operators import scene_splats  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--splats", type=int, default=1_000_000)
p.add_argument("--cameras", type=int, default=500)
p.add_argument("--json", type=Path)
args = p.parse_args()
bpy.ops.wm.read_factory_settings(use_empty=True)
rng = np.random.default_rng(0)
n = args.splats
q = rng.normal(size=(n, 4)).astype(np.float32)
q /= np.linalg.norm(q, axis=1, keepdims=True)
s = SplatSet(rng.normal(size=(n, 3)).astype(np.float32) * 20, q, rng.uniform(0.01, 0.2, (n, 3)).astype(np.float32),
             rng.uniform(0.05, 0.95, n).astype(np.float32), rng.normal(size=(n, 1, 3)).astype(np.float32))
t = time.perf_counter()
splats_bpy.import_splats(s, "bench")
t_import = time.perf_counter() - t
t = time.perf_counter()
back = scene_splats()
t_read = time.perf_counter() - t
K = np.array([[228.5, 0, 159.5], [0, 228.5, 119.5], [0, 0, 1]])
recs = []
for i in range(args.cameras):
    c2w = np.eye(4)
    c2w[:3, 3] = [i * 0.5, 0, 1.6]
    recs.append(CameraRecord(f"q_{i:04d}.png", K, 320, 240, c2w, inliers=100 + i))
t = time.perf_counter()
cameras_bpy.add_cameras(recs, "MACE queries")
t_cams = time.perf_counter() - t
out = {"splats": n, "import_splats_s": t_import, "read_back_s": t_read, "exact": bool(np.array_equal(back.positions_N3, s.positions_N3)),
       "cameras": args.cameras, "add_cameras_s": t_cams, "targets": {"import_splats_s": 15.0, "add_cameras_s": 3.0},
       "blender": ".".join(map(str, bpy.app.version))}
print(json.dumps(out))
if args.json:
    args.json.write_text(json.dumps(out, indent=1))
