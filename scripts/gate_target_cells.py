"""How many cells per view the gate's targets need: each expert's mean loss on 512 / 256 / 128 sampled cells of
every augmented view of a buffer, the argmin compared with 512's (and 512 with another sample), and the time.

    .venv/bin/python scripts/gate_target_cells.py MAP.mace BUFFER.pt

BUFFER.pt: a TrainingBuffer's tensors as scripts/region_sweep.py caches them (~/.cache/mace/region_sweep/buf_4.pt).
docs/results/gate_target_cells_default_k4.txt holds the run behind GateTrainConfig.cells_per_image.
"""
import sys
import time
from pathlib import Path

import torch

from mace_engine.model.mapfile import load_map
from mace_engine.train.buffer import TrainingBuffer
from mace_engine.train.gate_targets import expert_losses
from mace_engine.train.gate_training import GateTrainConfig, rows_per_view

CLAMP_PX = GateTrainConfig().target_clamp_px
m = load_map(sys.argv[1])
buf = TrainingBuffer(**torch.load(Path(sys.argv[2]), weights_only=True))
rows = rows_per_view(buf)
experts = m.experts
res = {}
for cells in (512, 256, 128):
    t = time.perf_counter()
    L = expert_losses(experts, buf, rows, CLAMP_PX, cells, seed=0)
    res[cells] = (L.argmin(1), time.perf_counter() - t)
    print(cells, "cells:", round(res[cells][1], 1), "s", flush=True)
L2 = expert_losses(experts, buf, rows, CLAMP_PX, 512, seed=1).argmin(1)
for c in (512, 256, 128):
    print(c, "agree with 512 (seed 0):", float((res[c][0] == res[512][0]).float().mean()))
print("512 seed 1 vs seed 0:", float((L2 == res[512][0]).float().mean()), "views", len(rows))
