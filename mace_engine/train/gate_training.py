"""Training the gate: a supervised router with ALF-LB, toward targets from frozen experts.

Target of image i (``train.gate_targets``): k* = argmin_k of expert k's reprojection loss on i's cells under
i's ground-truth pose (soft clamp ``target_clamp_px``). The gate is trained with cross-entropy on its raw
logits z (the router bias gets no gradient, as in DeepSeek-V3's auxiliary-loss-free balancing: it only
steers selection); ALF-LB moves the bias from the usage of Gumbel-softmax(z + b) weights."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mace_engine.data import Frame
from mace_engine.data.images import load_frame_image
from mace_engine.encoders import Encoder
from mace_engine.encoders.texture import textured_cells
from mace_engine.model.gate import MIN_EMBED_CELLS, Gate, embed
from mace_engine.progress import Progress
from mace_engine.train.balance import Balancer, gumbel_weights
from mace_engine.train.buffer import TrainingBuffer, to_tensor

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GateTrainConfig:
    # 600 -> 1800 (a few seconds): queries routed as Poker would route them 86 -> 88 % (default town)
    iterations: int = 1800
    batch: int = 64
    lr: float = 1e-3
    target_clamp_px: float = 10.0
    # Cells per image or view whose mean loss picks its target expert. On the default town's K = 4 map
    # (5130 augmented views) 128 cells pick the same expert as 512 for 99.86 % of the views (256: 99.90 %;
    # 512 with another sample: 99.98 %) in 30 s instead of 84 s, and the targets are computed twice a map.
    cells_per_image: int = 128
    # The targets read in rounds (``gate_targets.expert_targets``): every expert on the first
    # ``target_first_cells`` of those cells, then twice as many per round for the experts still within
    # ``target_z`` standard errors of the best. >= cells_per_image: every cell of every sample (the maps
    # before it).
    target_first_cells: int = 16
    target_z: float = 3.0
    # Train on the buffer's augmented views (scale, rotation, brightness) as well as the mapping images: the
    # queries are seen from other places and angles. Default town, one K = 4 map (width 256, 4000
    # iterations), 120 queries: the gate picks Poker's expert for 81 % -> 92 %, 69 % -> 79 % localized,
    # median 3.5 -> 2.7-2.9 m (Poker's 2.7 m); scripts/gate_study.py.
    augmented_views: bool = True
    # Visual words of the gate's VLAD embedding (0: per-channel mean and std, the maps before them).
    # Default town, a K = 4 map, 120 queries, the same samples and targets, 3 gate seeds each
    # (scripts/gate_embedding_study.py, docs/results/gate_embedding_study_default.txt): queries routed to an
    # expert that puts them within 25 cm / 2 deg after refinement: mean/std 92.5 %, VLAD on 8 / 16 / 32 / 64
    # words 97.2 / 99.4 / 98.9 / 100 % (a histogram of the same words: 76 / 86 / 96 / 97 %).
    # 32 words: a 2048-d input, 2.1 MB of gate weights.
    words: int = 32
    # The gate's retrieval memory (``Gate.remember``): the final gate keeps its training samples' embeddings
    # (PCA to ``knn_dims``, fp16) and targets, and routing multiplies its probabilities by the vote of the
    # ``knn`` nearest, raised to ``vote_power``. 0: no memory (the maps before it). Large town, K = 4, one map
    # of 6000 iterations, 120 queries within 25 cm / 2 deg (docs/results/gate_memory_large_6000.txt): the MLP
    # alone 81.7 %, power 1 (session 33's product) 85.0 %, 8 86.7 %, 16 87.5 % (Poker 95.8 %); at 1200
    # iterations 39.2 / 40.8 / 41.7 / 41.7 %. At 16 the vote decides and the MLP breaks its ties. Seed 1 (a
    # good MLP): 85.8 % with and without the memory at 16. On by default since session 63: over the 8 maps
    # measured with and without it (both towns, both seeds, float32 and bf16) it put +7, +2, +1, +1 and four
    # times +0 queries of 120 within 25 cm / 2 deg, never fewer (docs/results/LOG.md, "The gate's memory by
    # default"); it costs about 4 MB of weights run a query and a few ms.
    knn: int = 5
    knn_dims: int = 256
    vote_power: float = 16.0
    seed: int = 0


@torch.no_grad()
def image_embeddings(encoder: Encoder, frames: list[Frame], short_side: int, min_cell_std: float = 0.0,
                     words_WC: torch.Tensor | None = None) -> torch.Tensor:
    """(F, D) gate inputs (``embed`` with ``words_WC``) of the mapping images at the working resolution (no
    augmentation), over the cells with at least ``min_cell_std`` of texture, as the localizer computes them."""
    out = []
    with Progress("gate embeddings", len(frames)) as bar:
        for i, f in enumerate(frames):
            image, _ = load_frame_image(f, short_side)
            keep_N = textured_cells(image, encoder.cell_offset_px, min_cell_std).reshape(-1)
            out.append(embed(encoder(to_tensor(image)[None])[0], keep_N, words_WC))
            bar.update_to(i + 1)
    return torch.stack(out)


def _rows_by(index_N: torch.Tensor, n: int) -> list[torch.Tensor]:
    """Buffer rows grouped by ``index_N`` (values in 0..n-1), one tensor per value, in row order."""
    order = torch.argsort(index_N, stable=True)
    return list(torch.split(order, torch.bincount(index_N, minlength=n).tolist()))


def rows_per_frame(buf: TrainingBuffer, n_frames: int) -> list[torch.Tensor]:
    return _rows_by(buf.frame_V[buf.view_N], n_frames)


def rows_per_view(buf: TrainingBuffer) -> list[torch.Tensor]:
    """The buffer rows of each augmented view (``build_buffer`` keeps every valid, textured cell of a view,
    but the last view's may be cut short)."""
    return _rows_by(buf.view_N, len(buf.w2c_V34))


@torch.no_grad()
def view_embeddings(buf: TrainingBuffer, rows_V: list[torch.Tensor],
                    words_WC: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(V', D) gate inputs (``embed`` with ``words_WC``) of the augmented views with at least
    ``MIN_EMBED_CELLS`` cells (their cells are the ones the localizer would keep in that image) and the
    indices of those views (V',)."""
    ok_V = torch.tensor([len(r) >= MIN_EMBED_CELLS for r in rows_V], dtype=torch.bool)
    idx = torch.nonzero(ok_V).squeeze(1)
    emb = [embed(buf.feats_NC[rows_V[v]].float().T, None, words_WC) for v in idx.tolist()]
    C = buf.feats_NC.shape[1]
    return (torch.stack(emb) if emb else torch.zeros(0, len(words_WC) * C if words_WC is not None else 2 * C)), idx


def train_gate(gate: Gate, emb_FD: torch.Tensor, target_F: torch.Tensor, cfg: GateTrainConfig,
               balancer: Balancer, tau: float) -> list[dict]:
    """Returns the log: ``[{"it", "loss", "acc", "usage", "bias"}]`` every 50 iterations."""
    gen = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.AdamW(gate.parameters(), lr=cfg.lr, weight_decay=1e-4)  # bias_K is a buffer: no gradient
    hist = []
    gate.train()
    for it in range(cfg.iterations):
        idx = torch.randint(len(emb_FD), (min(cfg.batch, len(emb_FD)),), generator=gen)
        z = gate(emb_FD[idx])
        loss = F.cross_entropy(z, target_F[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        balancer.update(gumbel_weights(z.detach(), gate.bias_K, tau, gen))
        if it % 50 == 0 or it == cfg.iterations - 1:
            with torch.no_grad():
                k = (gate(emb_FD) + gate.bias_K).argmax(dim=1)
            hist.append({"it": it, "loss": loss.item(), "acc": (k == target_F).float().mean().item(), **balancer.state()})
    gate.eval()
    log.info("gate: target accuracy %.1f%% (training images), usage %s, bias %s", 100 * hist[-1]["acc"],
             np.round(hist[-1]["usage"], 3).tolist(), np.round(hist[-1]["bias"], 3).tolist())
    return hist
