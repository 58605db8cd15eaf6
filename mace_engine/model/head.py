"""The expert: ACE's regression head with an optional GLACE-style position decoder.

Input: encoder features ``(B, C, h, w)``. Output: scene coordinates ``(B, 3, h, w)`` in the world frame
of the capture (its unit). Architecture (ACE): 1x1 convolutions of width ``width``; a first block
``res3_conv1..3`` with a skip (``head_skip``: identity, or a 1x1 projection when C != width);
``blocks`` residual blocks ``{k}c0..{k}c2``; ``fc1, fc2``; ``fc3`` with a homogeneous 4th channel turned
into a positive scale by ACE's softplus (``1 / h`` in [min_scale, max_scale] = [0.01, 4]).

Centre: ACE adds one ``mean`` (the mean camera position). The position decoder (GLACE) instead predicts
``n_centres`` extra logits from ``fc3`` and adds ``softmax(logits) @ centres_N3``, the centres being a
k-means of the training camera positions; ``n_centres == 1`` is exactly ACE.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

MIN_SCALE, MAX_SCALE = 0.01, 4.0


@dataclass(frozen=True)
class HeadConfig:
    in_channels: int = 64
    width: int = 512
    blocks: int = 1
    n_centres: int = 50


class ExpertHead(nn.Module):
    def __init__(self, cfg: HeadConfig, centres_N3: torch.Tensor):
        super().__init__()
        if centres_N3.shape != (cfg.n_centres, 3):
            raise ValueError(f"centres must be ({cfg.n_centres}, 3), got {tuple(centres_N3.shape)}")
        self.cfg = cfg
        W = cfg.width
        self.head_skip = nn.Identity() if cfg.in_channels == W else nn.Conv2d(cfg.in_channels, W, 1)
        self.res3_conv1 = nn.Conv2d(cfg.in_channels, W, 1)
        self.res3_conv2 = nn.Conv2d(W, W, 1)
        self.res3_conv3 = nn.Conv2d(W, W, 1)
        self.res_blocks = []
        for k in range(cfg.blocks):
            convs = tuple(nn.Conv2d(W, W, 1) for _ in range(3))
            for j, c in enumerate(convs):
                self.add_module(f"{k}c{j}", c)  # ACE's key names
            self.res_blocks.append(convs)
        self.fc1 = nn.Conv2d(W, W, 1)
        self.fc2 = nn.Conv2d(W, W, 1)
        self.fc3 = nn.Conv2d(W, 4 + (cfg.n_centres if cfg.n_centres > 1 else 0), 1)
        self.register_buffer("max_inv_scale", torch.tensor([1.0 / MAX_SCALE]))
        self.register_buffer("min_inv_scale", torch.tensor([1.0 / MIN_SCALE]))
        self.register_buffer("h_beta", torch.tensor([math.log(2) / (1.0 - 1.0 / MAX_SCALE)]))
        self.register_buffer("centres", centres_N3.detach().float().clone())

    def forward(self, feats_BCHW: torch.Tensor) -> torch.Tensor:
        B, C, H, W = feats_BCHW.shape
        pts_N3 = self.points(feats_BCHW.permute(0, 2, 3, 1).reshape(-1, C))
        return pts_N3.reshape(B, H, W, 3).permute(0, 3, 1, 2)

    def points(self, feats_NC: torch.Tensor) -> torch.Tensor:
        """Scene coordinates ``(N, 3)`` for feature rows ``(N, C)``. The 1x1 convolutions run as matrix
        products (the fast path on CPU, bf16 included); weights keep ACE's Conv2d layout and names."""
        x = F.relu(_lin(self.res3_conv1, feats_NC))
        x = F.relu(_lin(self.res3_conv2, x))
        x = F.relu(_lin(self.res3_conv3, x))
        res = (feats_NC if isinstance(self.head_skip, nn.Identity) else _lin(self.head_skip, feats_NC)) + x
        for c0, c1, c2 in self.res_blocks:
            x = F.relu(_lin(c0, res))
            x = F.relu(_lin(c1, x))
            x = F.relu(_lin(c2, x))
            res = res + x
        out = _lin(self.fc3, F.relu(_lin(self.fc2, F.relu(_lin(self.fc1, res))))).float()
        # ACE's homogeneous scale: softplus keeps h >= 1 / MAX_SCALE; the clamp keeps it <= 1 / MIN_SCALE.
        h_N1 = (F.softplus(out[:, 3:4], beta=float(self.h_beta)) + self.max_inv_scale).clamp(max=float(self.min_inv_scale))
        offset_N3 = out[:, :3] / h_N1
        if self.cfg.n_centres == 1:
            return offset_N3 + self.centres
        return offset_N3 + torch.softmax(out[:, 4:], dim=1) @ self.centres

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @torch.no_grad()
    def start_from(self, other: "ExpertHead") -> None:
        """Copy ``other``'s weights (the same input, width and blocks, else ValueError; the centres may
        differ): every layer as it is, and each of this head's centre logits from ``other``'s logit of the
        centre nearest to it, so that a point which ``other`` put near a centre starts near the same place
        here (the mixture over this head's centres only, renormalised by the softmax). Mismatched decoders:
        several centres here and one there give equal logits (the mixture starts at this head's centres'
        mean); one centre here and several there copy the offset and scale only (the point moves to this
        head's one centre)."""
        mine, other_state = self.state_dict(), other.state_dict()
        here, there = sorted(set(mine) - set(other_state)), sorted(set(other_state) - set(mine))
        if here or there:  # a layer only one head has would stay random, or be dropped, without a word
            raise ValueError(f"start_from: the heads' layers differ ({self.cfg.blocks} residual blocks and width "
                             f"{self.cfg.width} here, {other.cfg.blocks} and {other.cfg.width} there): only here "
                             f"{', '.join(here[:3]) or '-'}; only there {', '.join(there[:3]) or '-'}")
        # fc3 is copied row by row below; the centres stay this head's own.
        theirs = {k: v for k, v in other_state.items() if k != "centres" and not k.startswith("fc3.")}
        for k, v in theirs.items():
            if v.shape != mine[k].shape:
                raise ValueError(f"start_from: {k} is {tuple(v.shape)} in the other head, {tuple(mine[k].shape)} here")
            mine[k].copy_(v)
        near_N = (torch.cdist(self.centres, other.centres).argmin(dim=1)
                  if self.cfg.n_centres > 1 and other.cfg.n_centres > 1 else None)
        for name in ("weight", "bias"):
            src, dst = getattr(other.fc3, name), getattr(self.fc3, name)
            dst[:4] = src[:4]
            if self.cfg.n_centres > 1:  # one centre there: every logit equal
                dst[4:] = src[4:][near_N] if near_N is not None else 0


def _lin(conv: nn.Conv2d, x_NC: torch.Tensor) -> torch.Tensor:
    return F.linear(x_NC, conv.weight.view(conv.out_channels, conv.in_channels), conv.bias)


def head_from_state_dict(state: dict[str, torch.Tensor]) -> ExpertHead:
    """Rebuild a head from its state_dict alone (ours, or an ACE head file with ``mean``)."""
    state = dict(state)
    if "mean" in state and "centres" not in state:  # ACE head file
        state["centres"] = state.pop("mean").reshape(1, 3)
        for k in ("max_scale", "min_scale"):
            state.pop(k, None)
    in_channels = state["res3_conv1.weight"].shape[1]
    width = state["res3_conv1.weight"].shape[0]
    blocks = len({m.group(1) for k in state if (m := re.match(r"^(\d+)c0\.weight$", k))})
    n_centres = state["centres"].shape[0]
    head = ExpertHead(HeadConfig(in_channels, width, blocks, n_centres), state["centres"])
    head.load_state_dict(state)
    return head
