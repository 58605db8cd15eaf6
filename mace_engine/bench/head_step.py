"""``mace bench head-step``: one training step of an ACE-sized head, fp32 vs bf16 autocast (and the
1x1-convolution form vs the matrix-product form the engine uses), measured in one run."""
from __future__ import annotations

import platform
import time

import torch
import torch.nn.functional as F

from mace_engine.model.head import ExpertHead, HeadConfig
from mace_engine.precision import bf16_is_native, torch_cpu_capability
from mace_engine.train.loss import reprojection_loss


def _step_time(head: ExpertHead, opt, feats_NC, pixel_N2, w2c_N34, K_N33, bf16: bool, conv: bool, reps: int) -> float:
    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            if conv:
                pred = head(feats_NC.T.reshape(1, feats_NC.shape[1], -1, 1)).reshape(3, -1).T
            else:
                pred = head.points(feats_NC)
        loss, _ = reprojection_loss(pred.float(), pixel_N2, w2c_N34, K_N33, 10.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    for _ in range(2):
        step()
    t = time.perf_counter()
    for _ in range(reps):
        step()
    return (time.perf_counter() - t) / reps


def cpu_model() -> str:
    """The CPU's model name (Linux), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), platform.processor())
    except OSError:
        return platform.processor()


def run_head_step(batch: int = 5120, width: int = 512, channels: int = 64, reps: int = 10) -> dict:
    torch.manual_seed(0)
    head = ExpertHead(HeadConfig(channels, width, 1, 50), torch.randn(50, 3))
    opt = torch.optim.AdamW(head.parameters(), 1e-4)
    feats = torch.randn(batch, channels)
    pixel = torch.rand(batch, 2) * 300
    w2c = torch.eye(4)[:3].expand(batch, 3, 4).clone()
    w2c[:, 2, 3] = 10.0
    K = torch.tensor([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]]).expand(batch, 3, 3).clone()
    rows = []
    for conv in (False, True):
        for bf16 in (False, True):
            s = _step_time(head, opt, feats, pixel, w2c, K, bf16, conv, reps)
            rows.append({"form": "conv1x1" if conv else "matmul", "precision": "bf16" if bf16 else "fp32",
                         "ms_per_step": 1e3 * s, "cells_per_s": batch / s})
    base = next(r for r in rows if r["form"] == "matmul" and r["precision"] == "fp32")["ms_per_step"]
    for r in rows:
        r["speedup_vs_matmul_fp32"] = base / r["ms_per_step"]
    return {"benchmark": "head-step", "batch": batch, "width": width, "channels": channels,
            "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
            "cpu_model": cpu_model(), "cpu_capability": torch_cpu_capability(),
            "bf16_native": bf16_is_native(),
            "torch": torch.__version__, "rows": rows}
