"""The gating network: an image-level embedding of the frozen encoder features (VLAD over the gate's visual
words, :mod:`mace_engine.model.visual_words`; maps from before them: per-channel mean and standard deviation
over the cells) -> MLP -> one logit per expert; a router bias ``bias_K`` (not trained by gradients: ALF-LB
moves it, see :mod:`mace_engine.train.balance`) is added before routing. Inference routes to
``argmax(z + b)``: one expert per image; a gate with a retrieval memory (``Gate.remember``) routes to the argmax
of softmax(z + b) times the vote of the mapping samples nearest the image, raised to the memory's power. The
state dict describes the architecture (and holds the words and the memory)."""
from __future__ import annotations

from dataclasses import dataclass, replace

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
    # A retrieval memory (``Gate.remember``): M training samples' embeddings, PCA-reduced to R dimensions,
    # and their targets; routing multiplies the MLP's probabilities by the vote of the ``knn`` nearest, raised
    # to ``vote_power`` (0: the MLP alone; large: the vote decides, the MLP breaks ties). memory 0: none.
    memory: int = 0
    memory_dims: int = 0
    knn: int = 0
    vote_power: float = 1.0

    @property
    def embedding_dim(self) -> int:
        return self.words * self.channels if self.words else 2 * self.channels


MIN_EMBED_CELLS = 8


def valid_vote_power(power: float) -> bool:
    """A memory's vote power is finite and >= 0 (NaN is neither)."""
    return 0 <= power < float("inf")


#: Added to every expert's share of the memory's vote before it multiplies the MLP's probabilities: an expert
#: none of the nearest samples names keeps a say where the MLP is sure of it.
VOTE_FLOOR = 0.01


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
        if cfg.memory:
            self._memory_buffers(torch.zeros(cfg.embedding_dim), torch.zeros(cfg.embedding_dim, cfg.memory_dims),
                                 torch.zeros(cfg.memory, cfg.memory_dims), torch.zeros(cfg.memory, dtype=torch.long),
                                 cfg.knn, cfg.vote_power)

    def _memory_buffers(self, mean_D, basis_DR, memory_MR, target_M, knn: int, power: float) -> None:
        self.register_buffer("knn", torch.tensor(knn))  # in the state dict, so the map describes its gate
        self.register_buffer("vote_power", torch.tensor(float(power)))
        self.register_buffer("memory_mean_D", mean_D.float())
        self.register_buffer("memory_basis_DR", basis_DR.half())  # fp16: half the bytes, same neighbours
        self.register_buffer("memory_MR", memory_MR.half())
        self.register_buffer("memory_target_M", target_M.long())

    @torch.no_grad()
    def remember(self, emb_SD: torch.Tensor, target_S: torch.Tensor, knn: int, dims: int, power: float = 1.0) -> None:
        """Keep a retrieval memory of S training samples (gate inputs ``emb_SD`` and their target experts):
        their PCA to ``dims`` dimensions (fewer where S or D is smaller), unit-normalised, in fp16. From then
        on ``probs`` multiplies the MLP's probabilities by the similarity-weighted vote of the ``knn`` samples
        nearest the image (cosine in that space), each expert's share plus ``VOTE_FLOOR``, raised to ``power``.

        Why: the MLP fits its training images (99.5 % of their targets on the large town) but routes the
        queries, seen from other angles and heights, less well (89 %); a vote of the nearest mapping images
        is place recognition, which is what the gate has to do (docs/results/LOG.md, "The gate's memory")."""
        if knn < 1 or dims < 1 or not valid_vote_power(power):
            raise ValueError(f"a gate memory needs knn >= 1, dims >= 1 and a finite power >= 0, got {knn}, {dims}, {power}")
        mean_D = emb_SD.float().mean(dim=0)
        x_SD = emb_SD.float() - mean_D
        _, _, v_RD = torch.linalg.svd(x_SD, full_matrices=False)
        basis_DR = v_RD[:dims].T.contiguous()
        knn = min(knn, len(emb_SD))
        self._memory_buffers(mean_D, basis_DR, F.normalize(x_SD @ basis_DR, dim=1), target_S, knn, power)
        self.cfg = replace(self.cfg, memory=len(emb_SD), memory_dims=basis_DR.shape[1], knn=knn, vote_power=power)

    def set_vote_power(self, power: float) -> None:
        """Weigh the memory's vote by ``power`` from now on (``remember``'s ``power``; needs a memory)."""
        if not self.cfg.memory or not valid_vote_power(power):
            raise ValueError(f"a vote power needs a gate memory and a finite power >= 0, got {power}")
        self.vote_power.fill_(float(power))
        self.cfg = replace(self.cfg, vote_power=float(power))

    @torch.no_grad()
    def vote(self, emb_BD: torch.Tensor, skip_BM: torch.Tensor | None = None) -> torch.Tensor:
        """(B, K) each expert's share of the similarity-weighted vote of the memory's ``knn`` samples nearest
        each embedding (needs ``remember``); ``skip_BM`` (bool): memory samples that may not vote for that
        embedding (a mapping image's own samples, for an honest routing of the mapping images)."""
        q_BR = F.normalize((emb_BD.float() - self.memory_mean_D) @ self.memory_basis_DR.float(), dim=1)
        sim_BM = q_BR @ self.memory_MR.float().T
        if skip_BM is not None:
            sim_BM = sim_BM.masked_fill(skip_BM, -1.0)  # below any cosine: the last to be picked, no vote (clamp)
        sim_Bn, idx_Bn = sim_BM.topk(self.cfg.knn, dim=1)  # n = knn
        votes_BK = torch.zeros(len(emb_BD), self.cfg.experts).scatter_add_(
            1, self.memory_target_M[idx_Bn], sim_Bn.clamp(min=1e-6))  # a negative cosine is no vote
        return votes_BK / votes_BK.sum(dim=1, keepdim=True)

    def embed(self, feats_Chw: torch.Tensor, keep_N: torch.Tensor | None = None) -> torch.Tensor:
        """This gate's input from an image's features ``(C, h, w)`` or cells ``(C, N)``: see ``embed``."""
        return embed(feats_Chw, keep_N, self.words_WC)

    def forward(self, emb_BD: torch.Tensor) -> torch.Tensor:
        """Raw logits z (B, K), without the router bias."""
        x = F.relu(self.fc1(self.norm(emb_BD)))
        return self.fc3(F.relu(self.fc2(x)))

    @torch.no_grad()
    def readout(self, emb_BD: torch.Tensor, skip_BM: torch.Tensor | None = None) -> GateReadout:
        """Everything routing and reporting need from one pass of the MLP and (with a memory) one vote: the
        routing probabilities (``probs``), the confidence's probabilities and the vote (``vote``'s
        ``skip_BM``)."""
        logp_BK, vote_BK = self._logits_and_vote(emb_BD, skip_BM)
        if vote_BK is None:
            p_BK = logp_BK.exp()
            return GateReadout(p_BK, p_BK, None)
        power = float(self.vote_power)
        p_BK = _times_vote(logp_BK, vote_BK, power)
        return GateReadout(p_BK, p_BK if power <= 1 else _times_vote(logp_BK, vote_BK, 1.0), vote_BK)

    @torch.no_grad()
    def route(self, emb_BD: torch.Tensor, skip_BM: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(expert index (B,), confidence (B,)): the argmax of ``probs`` and the gate's confidence in it
        (``GateReadout.confidence``)."""
        r = self.readout(emb_BD, skip_BM)
        k_B = r.probs_BK.argmax(dim=-1)
        return k_B, r.confidence(k_B)

    @torch.no_grad()
    def probs(self, emb_BD: torch.Tensor, skip_BM: torch.Tensor | None = None,
              power: float | None = None) -> torch.Tensor:
        """(B, K) softmax of the biased logits z + b, with a memory times its vote (+ ``VOTE_FLOOR``; ``vote``'s
        ``skip_BM``) raised to ``vote_power`` (or ``power``) and renormalised: the routing order per expert."""
        logp_BK, vote_BK = self._logits_and_vote(emb_BD, skip_BM)
        if vote_BK is None:
            return logp_BK.exp()
        return _times_vote(logp_BK, vote_BK, float(self.vote_power) if power is None else power)

    def _logits_and_vote(self, emb_BD: torch.Tensor, skip_BM: torch.Tensor | None):
        """log softmax(z + b) (B, K) and the memory's vote (B, K), or None without a memory."""
        logp_BK = torch.log_softmax(self(emb_BD) + self.bias_K, dim=-1)
        return logp_BK, (self.vote(emb_BD, skip_BM) if self.cfg.memory else None)


@dataclass(frozen=True)
class GateReadout:
    """A batch of B images through the gate (``Gate.readout``), each quantity (B, K)."""
    probs_BK: torch.Tensor  # routing probabilities: softmax(z + b) times the vote at ``vote_power``
    # The confidence's: the same at power min(``vote_power``, 1) (without a memory: softmax(z + b)). At power 16
    # the routing probability is ~1 for nearly every image and says little: on the large town's seed-0 map it
    # ranked the queries MACE localizes above those it fails with AUROC 0.63, the power-1 probability 0.80
    # (``scripts/gate_confidence_study.py``).
    confident_BK: torch.Tensor
    vote_BK: torch.Tensor | None  # each expert's share of the memory's vote; None: no memory

    def confidence(self, k_B: torch.Tensor) -> torch.Tensor:
        """(B,) the gate's confidence in expert ``k_B`` (B,)."""
        return self.confident_BK.gather(1, k_B.long()[:, None]).squeeze(1)


def _times_vote(logp_BK: torch.Tensor, vote_BK: torch.Tensor, power: float) -> torch.Tensor:
    """softmax(log p + power * log(vote + VOTE_FLOOR)): the MLP's probabilities times the vote, renormalised;
    in log space, since a large power would underflow the floor's share (0.01 ** 16) next to a small p."""
    return torch.softmax(logp_BK + power * torch.log(vote_BK + VOTE_FLOOR), dim=-1)


MEMORY_KEYS = ("knn", "vote_power", "memory_mean_D", "memory_basis_DR", "memory_MR", "memory_target_M")


def without_memory(sd: dict) -> dict:
    """A gate state dict without its retrieval memory: the same MLP, words and bias (routing on z + b)."""
    return {k: v for k, v in sd.items() if k not in MEMORY_KEYS}


def memory_summary(sd: dict) -> dict | None:
    """A gate state dict's retrieval memory: samples, dimensions, neighbours voting and the vote's power (1 for
    the first memories, session 33's, which multiplied by the vote once and did not record a power); None: none."""
    if "memory_MR" not in sd:
        return None
    M, R = tuple(sd["memory_MR"].shape)
    return {"samples": M, "dims": R, "knn": int(sd["knn"]), "vote_power": float(sd.get("vote_power", 1.0))}


def gate_from_state_dict(sd: dict) -> Gate:
    """The gate a map saved: VLAD on its words when the state dict has them (``words_WC``), else mean/std."""
    words_WC = sd.get("words_WC")
    D = sd["fc1.weight"].shape[1]
    W, C = (words_WC.shape[0], words_WC.shape[1]) if words_WC is not None else (0, D // 2)
    mem = memory_summary(sd) or {"samples": 0, "dims": 0, "knn": 0, "vote_power": 1.0}
    sd = {**sd, "vote_power": torch.tensor(mem["vote_power"])} if mem["samples"] else sd
    g = Gate(GateConfig(channels=C, experts=sd["fc3.weight"].shape[0], hidden=sd["fc1.weight"].shape[0], words=W,
                        memory=mem["samples"], memory_dims=mem["dims"], knn=mem["knn"], vote_power=mem["vote_power"]),
             words_WC)
    g.load_state_dict(sd)
    g.eval()
    return g
