"""Train one expert head on a buffer with ACE's recipe: AdamW, one-cycle LR, reprojection loss,
bf16 autocast on CPUs that multiply bf16 natively (``mace_engine.precision``; ``mace bench head-step``)."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import torch

from mace_engine.model.head import ExpertHead
from mace_engine.precision import resolve_bf16
from mace_engine.progress import Progress
from mace_engine.train.buffer import TrainingBuffer
from mace_engine.train.loss import LossConfig, reprojection_loss, soft_clamp_width

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    # ~8 min of training at width 512 on 2 cores: a few-hundred-frame scene maps in under 10 min (ACE: 25k
    # steps on a GPU). `--iterations` scales time and accuracy together.
    iterations: int = 6000
    batch: int = 5120
    lr_max: float = 5e-3
    lr_start: float = 5e-4
    bf16: bool | None = None  # None: bf16 where the CPU has it natively, else float32
    seed: int = 0
    #: Gaussian noise added to the input features, as a fraction of each channel's spread in the buffer
    #: (GLACE's feature diffusion): a head that cannot memorise exact features must map a point's
    #: features from neighbouring views to one place, which pins its depth. None: ``build_map`` picks it
    #: from the capture (``mapping.auto_feature_noise``).
    feature_noise: float | None = None
    loss: LossConfig = field(default_factory=LossConfig)


@dataclass
class TrainLog:
    seconds: float = 0.0
    iterations: int = 0
    history: list[dict] = field(default_factory=list)  # {"it", "loss", "valid", "clamp_px", "lr"}


def feature_spread(buf: TrainingBuffer, rows: torch.Tensor | None = None) -> torch.Tensor:
    """Per-channel standard deviation of the buffer's features (a subsample of at most ~100k rows), the
    scale of the feature noise."""
    rows = torch.arange(len(buf)) if rows is None else rows
    return buf.feats_NC[rows[:: max(1, len(rows) // 100_000)]].float().std(dim=0)


def train_head(head: ExpertHead, buf: TrainingBuffer, cfg: TrainConfig, rows: torch.Tensor | None = None,
               task: str = "train") -> TrainLog:
    """Train ``head`` in place on buffer rows ``rows`` (default: all)."""
    if cfg.feature_noise is None:
        raise ValueError("TrainConfig.feature_noise is None: resolve it first (mapping.auto_feature_noise)")
    gen = torch.Generator().manual_seed(cfg.seed)
    rows = torch.arange(len(buf)) if rows is None else rows
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr_start)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr_max, total_steps=cfg.iterations,
                                                div_factor=cfg.lr_max / cfg.lr_start, pct_start=0.25,
                                                cycle_momentum=False)
    std_C = feature_spread(buf, rows) if cfg.feature_noise > 0 else None
    bf16 = resolve_bf16(cfg.bf16)
    head.train()
    out = TrainLog()
    perm = rows[torch.randperm(len(rows), generator=gen)]
    pos = 0
    t0 = time.perf_counter()
    with Progress(task, cfg.iterations) as bar:
        for it in range(cfg.iterations):
            if pos + cfg.batch > len(perm):
                perm, pos = rows[torch.randperm(len(rows), generator=gen)], 0
            idx = perm[pos:pos + cfg.batch]
            pos += cfg.batch
            view = buf.view_N[idx]
            clamp = soft_clamp_width(it / cfg.iterations, cfg.loss)
            feats_NC = buf.feats_NC[idx].float()
            if cfg.feature_noise > 0:
                feats_NC = feats_NC + cfg.feature_noise * std_C * torch.randn(feats_NC.shape, generator=gen)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                pred_N3 = head.points(feats_NC)
            target = buf.target_N3[idx] if buf.target_N3 is not None else None
            loss, valid = reprojection_loss(pred_N3.float(), buf.pixel_N2[idx], buf.w2c_V34[view], buf.K_V33[view],
                                            clamp, cfg.loss, target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if it % 100 == 0 or it == cfg.iterations - 1:
                out.history.append({"it": it, "loss": loss.item(), "valid": valid.float().mean().item(),
                                    "clamp_px": clamp, "lr": sched.get_last_lr()[0]})
                bar.update_to(it + 1)
    head.eval()
    out.seconds = time.perf_counter() - t0
    out.iterations = cfg.iterations
    log.info("%s: %d iterations in %.1f s, final loss %.2f, valid %.1f%%", task, cfg.iterations, out.seconds,
             out.history[-1]["loss"], 100 * out.history[-1]["valid"])
    return out
