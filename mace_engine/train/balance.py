"""ALF-LB: auxiliary-loss-free load balancing of the router (DeepSeek-V3 style).

Routing uses biased logits z + b. Soft weights alpha = Gumbel-softmax(z + b, tau) (differentiable
selection); usage EMA u <- gamma u + (1 - gamma) mean_batch(alpha); bias b <- b - eta (u - mean(u)).
An over-used expert's bias falls, an under-used one's rises; no loss term is added."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class BalanceConfig:
    enabled: bool = True
    tau: float = 1.0
    gamma: float = 0.9
    eta: float = 0.05


def gumbel_weights(logits_BK: torch.Tensor, bias_K: torch.Tensor, tau: float, generator: torch.Generator) -> torch.Tensor:
    u = torch.rand(logits_BK.shape, generator=generator).clamp(1e-9, 1 - 1e-9)
    return F.softmax((logits_BK + bias_K - torch.log(-torch.log(u))) / tau, dim=-1)


class Balancer:
    """Holds the usage EMA and updates the gate's ``bias_K`` in place."""

    def __init__(self, bias_K: torch.Tensor, cfg: BalanceConfig):
        self.bias_K = bias_K
        self.cfg = cfg
        self.usage_K = torch.full_like(bias_K, 1.0 / bias_K.numel())

    @torch.no_grad()
    def update(self, alpha_BK: torch.Tensor) -> None:
        self.usage_K.mul_(self.cfg.gamma).add_((1 - self.cfg.gamma) * alpha_BK.detach().mean(dim=0))
        if self.cfg.enabled:
            self.bias_K.sub_(self.cfg.eta * (self.usage_K - self.usage_K.mean()))

    def state(self) -> dict:
        return {"usage": self.usage_K.tolist(), "bias": self.bias_K.tolist()}
