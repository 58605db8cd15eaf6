"""ALF-LB: auxiliary-loss-free load balancing of the router (DeepSeek-V3 style).

Routing uses biased logits z + b. Soft weights alpha = Gumbel-softmax(z + b, tau) (differentiable
selection); usage EMA u <- gamma u + (1 - gamma) mean_batch(alpha); bias b <- b - eta (u - mean(u)).
An over-used expert's bias falls, an under-used one's rises; no loss term is added.

``BalanceConfig.target = "targets"`` (the default) steers u toward each expert's share of the gate's training
targets instead of the mean 1/K: MACE's experts own regions of unequal size, and balancing them to equal use
moves the bias until it, not the image, routes the gate's unsure queries (``Balancer``). ``"uniform"`` is
ALF-LB's rule as the issue states it; equal shares make the two the same."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


BALANCE_TARGETS = ("uniform", "targets")


@dataclass(frozen=True)
class BalanceConfig:
    enabled: bool = True
    tau: float = 1.0
    gamma: float = 0.9
    eta: float = 0.05
    #: the usage the bias steers toward: "targets" (each expert's share of the samples whose target it is;
    #: equal shares give ALF-LB's rule) or "uniform" (ALF-LB's mean usage, 1/K: interchangeable experts).
    target: str = "targets"

    def __post_init__(self):
        if self.target not in BALANCE_TARGETS:
            raise ValueError(f"balance target must be one of {BALANCE_TARGETS}, got {self.target!r}")

    @classmethod
    def of_gate(cls, gate_info: dict) -> "BalanceConfig":
        """The balancing a map's gate was trained with (``SceneMap.gate``: its ``balance``, ``tau`` and
        ``balance_target``; maps from before session 31 record no target: ALF-LB's uniform rule), so a gate
        retrained on the map's experts balances as the map's did (gamma and eta are not recorded: defaults)."""
        return cls(enabled=bool(gate_info.get("balance", True)), tau=float(gate_info.get("tau", cls.tau)),
                   target=gate_info.get("balance_target", "uniform"))


def gumbel_weights(logits_BK: torch.Tensor, bias_K: torch.Tensor, tau: float, generator: torch.Generator) -> torch.Tensor:
    u = torch.rand(logits_BK.shape, generator=generator).clamp(1e-9, 1 - 1e-9)
    return F.softmax((logits_BK + bias_K - torch.log(-torch.log(u))) / tau, dim=-1)


class Balancer:
    """Holds the usage EMA and updates the gate's ``bias_K`` in place, toward ``share_K`` (the usage each
    expert should have, summing to 1) under ``target = "targets"``, toward the mean usage under "uniform"
    (ALF-LB). ``Balancer.toward(bias_K, cfg, target_S)`` computes the share from the gate's targets.

    Why a share: the large town's K = 4 map (regions of 328 / 343 / 244 / 285 frames) ended its gate training
    with the bias at [-2.4, -2.5, +4.1, +0.8]; at the queries, less sure than the training images, the +4.1
    sent 42 of 120 to the smallest region's expert: 75.0 % within 25 cm / 2 deg on argmax(z + b), 85.8 % on
    argmax(z) (``scripts/gate_embedding_study.py`` cache, docs/results/LOG.md "The large town")."""

    def __init__(self, bias_K: torch.Tensor, cfg: BalanceConfig, share_K: torch.Tensor | None = None):
        self.bias_K = bias_K
        self.cfg = cfg
        self.usage_K = torch.full_like(bias_K, 1.0 / bias_K.numel())
        if (share_K is None) != (cfg.target == "uniform"):
            need = "needs" if share_K is None else "takes no"
            raise ValueError(f"balance target {cfg.target!r} {need} share_K")
        if share_K is not None and (share_K.shape != bias_K.shape or abs(float(share_K.sum()) - 1) > 1e-4):
            raise ValueError(f"share_K must be {tuple(bias_K.shape)} and sum to 1, got {share_K.tolist()}")
        self.share_K = None if share_K is None else share_K.to(bias_K)

    @classmethod
    def toward(cls, bias_K: torch.Tensor, cfg: BalanceConfig, target_S: torch.Tensor) -> "Balancer":
        """The balancer for a gate trained toward ``target_S`` (S expert indices): under "targets" the share
        of each expert is its fraction of the S samples."""
        share_K = None
        if cfg.target == "targets":
            share_K = torch.bincount(target_S, minlength=bias_K.numel()).to(bias_K) / len(target_S)
        return cls(bias_K, cfg, share_K)

    @torch.no_grad()
    def update(self, alpha_BK: torch.Tensor) -> None:
        self.usage_K.mul_(self.cfg.gamma).add_((1 - self.cfg.gamma) * alpha_BK.detach().mean(dim=0))
        if self.cfg.enabled:
            goal = self.usage_K.mean() if self.share_K is None else self.share_K
            self.bias_K.sub_(self.cfg.eta * (self.usage_K - goal))

    def state(self) -> dict:
        return {"usage": self.usage_K.tolist(), "bias": self.bias_K.tolist()}
