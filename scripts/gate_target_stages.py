"""The gate's targets read in rounds against every cell: on a K-expert map's own buffer (rebuilt with the map's
buffer config and seed), the samples build_map trains its gate on (mapping images, then augmented views),
each expert's argmin over ``cells_per_image`` cells (``expert_losses``, seeds 0 and 1: the sampling's own
spread), then ``expert_targets`` for each ``--first`` x ``--z``: agreement with seed 0's reference and time
(the "x faster" against the last reference run, seed 1's).

    .venv/bin/python scripts/gate_target_stages.py MAP.mace DATA [--first 16,32] [--z 2,3] [--buffer-cache F.pt]

``--buffer-cache``: the buffer's tensors, saved on the first run and loaded on the next.
"""
import argparse
import logging
import time
from pathlib import Path

import torch

from mace_engine.data import load_capture
from mace_engine.encoders import encoder_from_info
from mace_engine.model.gate import MIN_EMBED_CELLS
from mace_engine.model.mapfile import load_map
from mace_engine.train.augment import AugmentConfig
from mace_engine.train.buffer import BufferConfig, TrainingBuffer, build_buffer
from mace_engine.train.gate_targets import expert_losses, expert_targets
from mace_engine.train.gate_training import GateTrainConfig, rows_per_frame, rows_per_view

ap = argparse.ArgumentParser()
ap.add_argument("map")
ap.add_argument("data")
ap.add_argument("--first", default="16,32")
ap.add_argument("--z", default="2,3")
ap.add_argument("--buffer-cache", default=None)
args = ap.parse_args()
logging.basicConfig(level=logging.INFO)
m = load_map(args.map)
frames = load_capture(args.data).split("train")
cache = Path(args.buffer_cache) if args.buffer_cache else None
if cache is not None and cache.exists():
    buf = TrainingBuffer(**torch.load(cache, weights_only=True))
else:
    bcfg = m.config["map"]["buffer"]
    bcfg = BufferConfig(**{**bcfg, "augment": AugmentConfig(**bcfg["augment"])})
    seed = int(m.config["map"]["seed"])
    torch.manual_seed(seed)
    t = time.perf_counter()
    buf = build_buffer(encoder_from_info(m.encoder, None), frames, bcfg, seed=seed)
    print(f"buffer {time.perf_counter() - t:.0f} s, {len(buf)} cells, {len(buf.w2c_V34)} views", flush=True)
    if cache is not None:
        torch.save({k: v for k, v in vars(buf).items() if isinstance(v, torch.Tensor)}, cache)
rows_V = rows_per_view(buf)
rows = rows_per_frame(buf, len(frames)) + [r for r in rows_V if len(r) >= MIN_EMBED_CELLS]
g = GateTrainConfig()
bf16 = bool(m.config["map"]["train"]["bf16"])
print(f"{len(rows)} samples ({len(frames)} images), {g.cells_per_image} cells each, K = {len(m.experts)}, "
      f"bf16 {bf16}", flush=True)
ref = {}
for seed in (0, 1):
    t = time.perf_counter()
    ref[seed] = expert_losses(m.experts, buf, rows, g.target_clamp_px, g.cells_per_image, seed, bf16).argmin(1)
    ref_s = time.perf_counter() - t
    print(f"reference, seed {seed}: {ref_s:.1f} s", flush=True)
print(f"reference seed 1 agrees with seed 0 on {100 * (ref[1] == ref[0]).float().mean():.2f} %", flush=True)
for first in [int(v) for v in args.first.split(",")]:
    for z in [float(v) for v in args.z.split(",")]:
        t = time.perf_counter()
        out = expert_targets(m.experts, buf, rows, g.target_clamp_px, g.cells_per_image, 0, bf16, first, z)
        s = time.perf_counter() - t
        print(f"first {first:3d}, z {z:.1f}: {s:6.1f} s ({ref_s / s:.2f}x faster), agrees with the reference on "
              f"{100 * (out == ref[0]).float().mean():.2f} % ({int((out != ref[0]).sum())} samples differ)",
              flush=True)
