"""The gating network: an image-level embedding of the frozen encoder features (VLAD over the gate's visual
words, :mod:`mace_engine.model.visual_words`; maps from before them: per-channel mean and standard deviation
over the cells) -> MLP -> one logit per expert; a router bias ``bias_K`` (not trained by gradients: ALF-LB
moves it, see :mod:`mace_engine.train.balance`) is added before routing. Inference routes to
``argmax(z + b)``: one expert per image. The state dict describes the architecture (and holds the words)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from mace_engine.model.visual_words import vlad


@dataclass(frozen=True)
class GateConfig:
    channels: int  # encoder feature width C
    experts: int
    hidden: int = 256
    words: int = 0  # visual words W: the embedding is VLAD, W * C; 0: per-channel mean and std, 2C

    @property
    def embedding_dim(self) -> int:
        return self.words * self.channels if self.words else 2 * self.channels


MIN_EMBED_CELLS = 8


def embed(feats_Chw: torch.Tensor, keep_N: torch.Tensor | None = None, words_WC: torch.Tensor | None = None) -> torch.Tensor:
    """The gate's input from the cells, or from the kept ones (bool over the row-major grid; every cell when
    fewer than ``MIN_EMBED_CELLS`` are kept), float32: with ``words_WC`` their VLAD ``(W * C,)``, else their
    per-channel mean and standard deviation ``(2C,)``.

    Mapping and localization keep the textured cells (``encoders.texture``): sky and road, whose share of a
    frame swings with the camera's pitch and yaw, then do not drive the routing. Default town, a 4-expert
    map's experts, gate retrained on its 640 mapping images: the gate picks the expert Poker's inlier
    count picks for 73 % of the queries on every cell's statistics, 86 % on the textured cells'."""
    f = feats_Chw.reshape(feats_Chw.shape[0], -1).float()
    if keep_N is not None and int(keep_N.sum()) >= MIN_EMBED_CELLS:
        f = f[:, torch.as_tensor(keep_N)]
    if words_WC is not None:
        return vlad(f.T, words_WC)
    return torch.cat([f.mean(dim=1), f.std(dim=1)])


class Gate(nn.Module):
    def __init__(self, cfg: GateConfig, words_WC: torch.Tensor | None = None):
        super().__init__()
        if cfg.words and (words_WC is None or tuple(words_WC.shape) != (cfg.words, cfg.channels)):
            raise ValueError(f"a gate on {cfg.words} visual words needs a ({cfg.words}, {cfg.channels}) codebook")
        self.cfg = cfg
        if cfg.words:
            self.register_buffer("words_WC", words_WC.float().clone())
        else:
            self.words_WC = None
        self.norm = nn.LayerNorm(cfg.embedding_dim)
        self.fc1 = nn.Linear(cfg.embedding_dim, cfg.hidden)
        self.fc2 = nn.Linear(cfg.hidden, cfg.hidden)
        self.fc3 = nn.Linear(cfg.hidden, cfg.experts)
        self.register_buffer("bias_K", torch.zeros(cfg.experts))

    def embed(self, feats_Chw: torch.Tensor, keep_N: torch.Tensor | None = None) -> torch.Tensor:
        """This gate's input from an image's features ``(C, h, w)`` or cells ``(C, N)``: see ``embed``."""
        return embed(feats_Chw, keep_N, self.words_WC)

    def forward(self, emb_BD: torch.Tensor) -> torch.Tensor:
        """Raw logits z (B, K), without the router bias."""
        x = F.relu(self.fc1(self.norm(emb_BD)))
        return self.fc3(F.relu(self.fc2(x)))

    @torch.no_grad()
    def route(self, emb_BD: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(expert index (B,), confidence (B,)): argmax and softmax probability of z + b."""
        conf, k = self.probs(emb_BD).max(dim=-1)
        return k, conf

    @torch.no_grad()
    def probs(self, emb_BD: torch.Tensor) -> torch.Tensor:
        """(B, K) softmax of the biased logits z + b: the routing order and confidence per expert."""
        return torch.softmax(self(emb_BD) + self.bias_K, dim=-1)


def gate_from_state_dict(sd: dict) -> Gate:
    """The gate a map saved: VLAD on its words when the state dict has them (``words_WC``), else mean/std."""
    words_WC = sd.get("words_WC")
    D = sd["fc1.weight"].shape[1]
    W, C = (words_WC.shape[0], words_WC.shape[1]) if words_WC is not None else (0, D // 2)
    g = Gate(GateConfig(channels=C, experts=sd["fc3.weight"].shape[0], hidden=sd["fc1.weight"].shape[0], words=W),
             words_WC)
    g.load_state_dict(sd)
    g.eval()
    return g
