"""Joint fine-tuning of gate and experts, end to end through the reprojection loss.

Each step takes ``images`` mapping images x ``cells`` of their cells; the gate gives each image soft
weights alpha = Gumbel-softmax(z + b, tau); every expert predicts every cell (K x the cost of one
expert: training only) and the prediction is y = sum_k alpha_k f_k(x). ALF-LB updates the bias from
the weights' usage. At inference only argmax(z + b) runs."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import torch

from mace_engine.model.gate import Gate
from mace_engine.model.head import ExpertHead
from mace_engine.precision import resolve_bf16
from mace_engine.progress import Progress
from mace_engine.train.balance import Balancer, gumbel_weights
from mace_engine.train.buffer import TrainingBuffer
from mace_engine.train.loss import LossConfig, reprojection_loss
from mace_engine.train.trainer import feature_spread

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class JointConfig:
    iterations: int = 200
    images: int = 8
    cells: int = 640
    # Small: the experts are already fitted and the phase should mostly teach the gate. Default town, K=4,
    # gate-routed median query error: 2e-4 -> 18.6 m (one region's expert 2.5 m -> 12.4 m), 2e-5 -> 5.0 m,
    # no joint phase -> 8.8 m (routing 93 % vs 94 % of training images to their best expert).
    lr_experts: float = 2e-5
    lr_gate: float = 1e-4  # small: the soft mixture otherwise pulls routing onto a few generalist experts
    clamp_px: float = 3.0
    bf16: bool | None = None  # None: native bf16 only (mace_engine.precision)
    feature_noise: float = 0.0
    hard: bool = True
    seed: int = 0
    loss: LossConfig = field(default_factory=LossConfig)  # the experts' own (mapping passes TrainConfig.loss)


def mixture_weights(alpha_BK: torch.Tensor, hard: bool) -> torch.Tensor:
    """The weights the prediction mixes experts with: ``alpha_BK`` itself, or (``hard``) the one-hot of its
    argmax in the forward pass with alpha's gradient (straight-through)."""
    if not hard:
        return alpha_BK
    one_hot = torch.nn.functional.one_hot(alpha_BK.argmax(dim=1), alpha_BK.shape[1]).to(alpha_BK.dtype)
    return one_hot - alpha_BK.detach() + alpha_BK


def train_joint(gate: Gate, experts: list[ExpertHead], buf: TrainingBuffer, emb_FD: torch.Tensor,
                rows_F: list[torch.Tensor], cfg: JointConfig, balancer: Balancer, tau: float) -> list[dict]:
    gen = torch.Generator().manual_seed(cfg.seed)
    params = [{"params": [p for e in experts for p in e.parameters()], "lr": cfg.lr_experts},
              {"params": list(gate.parameters()), "lr": cfg.lr_gate}]
    opt = torch.optim.AdamW(params)
    frames_ok = torch.tensor([i for i, r in enumerate(rows_F) if len(r) > 0])
    std_C = feature_spread(buf) if cfg.feature_noise > 0 else None
    bf16 = resolve_bf16(cfg.bf16)
    hist = []
    for e in experts:
        e.train()
    gate.train()
    with Progress("joint", cfg.iterations) as bar:
        for it in range(cfg.iterations):
            img = frames_ok[torch.randint(len(frames_ok), (cfg.images,), generator=gen)]
            rows = torch.cat([rows_F[i][torch.randint(len(rows_F[i]), (cfg.cells,), generator=gen)] for i in img.tolist()])
            alpha_BK = gumbel_weights(gate(emb_FD[img]), gate.bias_K, tau, gen)
            alpha_NK = mixture_weights(alpha_BK, cfg.hard).repeat_interleave(cfg.cells, dim=0)
            feats = buf.feats_NC[rows].float()
            if std_C is not None:
                feats = feats + cfg.feature_noise * std_C * torch.randn(feats.shape, generator=gen)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                preds_KN3 = torch.stack([e.points(feats).float() for e in experts])
            pred_N3 = torch.einsum("nk,knc->nc", alpha_NK, preds_KN3)
            view = buf.view_N[rows]
            target = buf.target_N3[rows] if buf.target_N3 is not None else None
            loss, valid = reprojection_loss(pred_N3, buf.pixel_N2[rows], buf.w2c_V34[view], buf.K_V33[view],
                                            cfg.clamp_px, cfg.loss, target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            balancer.update(alpha_BK)
            if it % 25 == 0 or it == cfg.iterations - 1:
                hist.append({"it": it, "loss": loss.item(), "valid": valid.float().mean().item(), **balancer.state()})
                bar.update_to(it + 1)
    for e in experts:
        e.eval()
    gate.eval()
    return hist
