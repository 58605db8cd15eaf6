"""Render one region of the default town: the region proxy's data without the 760-frame render.

usage: python scripts/region_render.py [CLUSTER] [MARGIN_M] [WIDTH_PX]    (defaults 0, 10 and the preset's 320)

Renders, with the same spec and settings as ``mace synth default`` (seed 0), only region CLUSTER's
mapping frames (the k-means split of the town's 640 mapping cameras into 4, as ``mace map --experts 4``
and ``scripts/region_sweep.py`` make it), the other mapping frames within MARGIN_M metres of them (the
triangulation's neighbours across the border, and the border statistic's other-region cameras), and the
queries whose nearest mapping camera lies in the region. On a machine where the whole town takes an
hour to render (5 s a frame) region 0 takes about a third of that. WIDTH_PX renders the same frames (same
poses, same town) at another resolution, the preset's aspect and samples per pixel kept, the intrinsics
scaled: the resolution lever of the issue ("scale the budget, resolution and design") without a town render.

Writes ``~/.cache/mace/synth/default-seed0-v4-region{C}-m{M}/`` (``...-m{M}-w{WIDTH_PX}`` at another width;
ACE layout, as ``mace synth``; ``$MACE_CACHE`` moves it) and ``region.json`` there: CLUSTER, MARGIN_M, the town's mapping-frame count and each rendered
mapping frame's k-means label in the whole town, which ``scripts/region_sweep.py`` reads when given this
folder (``'{"data": FOLDER, ...}'``) instead of splitting the subset again.
"""
import json
import logging
import sys
from dataclasses import replace

import numpy as np

from mace_engine.synth.generate import SynthConfig, default_out, render_resumable
from mace_engine.synth.presets import PRESETS
from mace_engine.synth.spec import build_spec
from mace_engine.train.partition import nearest_camera, partition_cameras

logging.basicConfig(level=logging.INFO, format="%(message)s")
C = int(sys.argv[1]) if len(sys.argv) > 1 else 0
margin_m = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
preset = PRESETS["default"]
width_px = int(sys.argv[3]) if len(sys.argv) > 3 else preset.width
# The spec's random stream draws geometry only, so another size gives the same town and poses.
preset = replace(preset, width=width_px, height=round(width_px * preset.height / preset.width))
spec = build_spec(preset, 0)
# The ACE reader lists frames by file name; the names carry the spec's index, so this is its order.
train = sorted((f for f in spec["frames"] if f["split"] == "train"), key=lambda f: f["name"])
test = sorted((f for f in spec["frames"] if f["split"] == "test"), key=lambda f: f["name"])
pos_N3 = np.array([np.array(f["c2w"])[:3, 3] for f in train])
labels_N, _ = partition_cameras(pos_N3, 4, 0)
near_region_N = nearest_camera(pos_N3[labels_N == C], pos_N3)[1] <= margin_m
qpos_Q3 = np.array([np.array(f["c2w"])[:3, 3] for f in test])
q_label_Q = labels_N[nearest_camera(pos_N3, qpos_Q3)[0]]
frames = [f for f, keep in zip(train, near_region_N) if keep] + [f for f, l in zip(test, q_label_Q) if l == C]
sub = {**spec, "frames": frames}
size_tag = "" if width_px == PRESETS["default"].width else f"-w{width_px}"
town_out = default_out("default", 0)
out = town_out.with_name(f"{town_out.name}-region{C}-m{margin_m:g}{size_tag}")
logging.info("region %d: %d mapping frames (%d of the region), %d queries at %dx%d -> %s", C,
             int(near_region_N.sum()), int((labels_N == C).sum()), int((q_label_Q == C).sum()), preset.width,
             preset.height, out)
region = {"cluster": C, "margin_m": margin_m, "town_mapping_frames": len(train),
          "labels": {f["name"]: int(l) for f, l, keep in zip(train, labels_N, near_region_N) if keep}}
# An interrupted run resumes where it stopped; region.json is moved in with the frames.
render_resumable(sub, out, SynthConfig(), extra_files={"region.json": json.dumps(region)})
