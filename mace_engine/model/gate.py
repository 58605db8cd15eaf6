"""The gating network: an image-level embedding of the frozen encoder features (per-channel mean and
standard deviation over the cells) -> MLP -> one logit per expert; a router bias ``bias_K`` (not trained
by gradients: ALF-LB moves it, see :mod:`mace_engine.train.balance`) is added before routing.
Inference routes to ``argmax(z + b)``: one expert per image. The state dict describes the architecture."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class GateConfig:
    channels: int  # encoder feature width C; the embedding is 2C
    experts: int
    hidden: int = 256


MIN_EMBED_CELLS = 8


def embed(feats_Chw: torch.Tensor, keep_N: torch.Tensor | None = None) -> torch.Tensor:
    """(2C,) per-channel mean and standard deviation over the cells, or over the kept ones (bool over the
    row-major grid; every cell when fewer than ``MIN_EMBED_CELLS`` are kept), float32.

    Mapping and localization keep the textured cells (``encoders.texture``): sky and road, whose share of a
    frame swings with the camera's pitch and yaw, then do not drive the routing. Default town, a 4-expert
    map's experts, gate retrained on its 640 mapping images: the gate picks the expert Poker's inlier
    count picks for 73 % of the queries on every cell's statistics, 86 % on the textured cells'."""
    f = feats_Chw.reshape(feats_Chw.shape[0], -1).float()
    if keep_N is not None and int(keep_N.sum()) >= MIN_EMBED_CELLS:
        f = f[:, torch.as_tensor(keep_N)]
    return torch.cat([f.mean(dim=1), f.std(dim=1)])


class Gate(nn.Module):
    def __init__(self, cfg: GateConfig):
        super().__init__()
        self.cfg = cfg
        self.norm = nn.LayerNorm(2 * cfg.channels)
        self.fc1 = nn.Linear(2 * cfg.channels, cfg.hidden)
        self.fc2 = nn.Linear(cfg.hidden, cfg.hidden)
        self.fc3 = nn.Linear(cfg.hidden, cfg.experts)
        self.register_buffer("bias_K", torch.zeros(cfg.experts))

    def forward(self, emb_B2C: torch.Tensor) -> torch.Tensor:
        """Raw logits z (B, K), without the router bias."""
        x = F.relu(self.fc1(self.norm(emb_B2C)))
        return self.fc3(F.relu(self.fc2(x)))

    @torch.no_grad()
    def route(self, emb_B2C: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(expert index (B,), confidence (B,)): argmax and softmax probability of z + b."""
        conf, k = self.probs(emb_B2C).max(dim=-1)
        return k, conf

    @torch.no_grad()
    def probs(self, emb_B2C: torch.Tensor) -> torch.Tensor:
        """(B, K) softmax of the biased logits z + b: the routing order and confidence per expert."""
        return torch.softmax(self(emb_B2C) + self.bias_K, dim=-1)


def gate_from_state_dict(sd: dict) -> Gate:
    C2 = sd["fc1.weight"].shape[1]
    g = Gate(GateConfig(channels=C2 // 2, experts=sd["fc3.weight"].shape[0], hidden=sd["fc1.weight"].shape[0]))
    g.load_state_dict(sd)
    g.eval()
    return g
