"""The gate's targets: which frozen expert explains each training sample (a mapping image or an augmented
view) best, k* = argmin_k of expert k's mean reprojection loss on the sample's cells under its ground-truth
pose (soft clamp ``clamp_px``, pixels).

``expert_losses`` is the reference: every expert on the same ``cells`` sampled cells of every sample.
``expert_targets`` is what mapping runs: the same argmin, read in rounds. Most samples have an expert that
explains them far better than the others (their region's), and a few cells show it. Each round doubles the
cells read of the samples still open, and only for their contenders: the experts whose mean loss is within
``z`` standard errors of the best one's (a paired test over the same cells). A sample is closed when one
contender is left or all its cells are read; in the second case its answer is the reference's, on the very
same cells.
"""
from __future__ import annotations

import logging

import torch

from mace_engine.model.head import ExpertHead
from mace_engine.precision import resolve_bf16
from mace_engine.progress import Progress
from mace_engine.train.buffer import TrainingBuffer
from mace_engine.train.loss import LossConfig, reprojection_loss_per_cell

log = logging.getLogger(__name__)

#: The targets compare how well each expert explains an image: reprojection only, no depth prior (a
#: training regulariser, not evidence) and no triangulation term (not every cell has a target).
TARGET_LOSS = LossConfig(depth_prior=0.0, triangulation=0.0)


def sample_cells(rows_S: list[torch.Tensor], cells: int, seed: int) -> list[torch.Tensor]:
    """Up to ``cells`` buffer rows of each sample, a random order drawn sample by sample from ``seed``: both
    functions below see the same cells for the same seed."""
    gen = torch.Generator().manual_seed(seed)
    return [rows[torch.randperm(len(rows), generator=gen)[:cells]] for rows in rows_S]


@torch.no_grad()
def _expert_cell_losses(expert: ExpertHead, buf: TrainingBuffer, r_M: torch.Tensor, clamp_px: float, bf16: bool,
                        chunk: int, bar: Progress, done: int) -> torch.Tensor:
    """(M,) one expert's reprojection loss on buffer rows ``r_M``, in chunks of ``chunk`` rows: one forward
    per image and expert (512 rows) took 1.7x as long (167.5 vs 96.5 s on a K = 4 default-town map's 5770
    samples)."""
    out_M = torch.zeros(len(r_M))
    for s in range(0, len(r_M), chunk):
        r = r_M[s:s + chunk]
        view = buf.view_N[r]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = expert.points(buf.feats_NC[r].float()).float()
        out_M[s:s + chunk] = reprojection_loss_per_cell(pred, buf.pixel_N2[r], buf.w2c_V34[view], buf.K_V33[view],
                                                        clamp_px, TARGET_LOSS)
        bar.update_to(done + s + len(r))
    return out_M


@torch.no_grad()
def cell_losses(experts: list[ExpertHead], buf: TrainingBuffer, r_M: torch.Tensor, clamp_px: float,
                bf16: bool, chunk: int = 65536) -> torch.Tensor:
    """(M, K) reprojection loss of each expert on buffer rows ``r_M``."""
    with Progress("gate targets", len(r_M) * len(experts)) as bar:
        return torch.stack([_expert_cell_losses(e, buf, r_M, clamp_px, bf16, chunk, bar, k * len(r_M))
                            for k, e in enumerate(experts)], dim=1) if experts else torch.zeros(len(r_M), 0)


def _flatten(picks: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows of all samples in one tensor (M,), the sample of each row (M,) and each sample's count (S,)."""
    count_S = torch.tensor([len(r) for r in picks], dtype=torch.long)
    r_M = torch.cat(picks) if picks else torch.zeros(0, dtype=torch.long)
    return r_M, torch.repeat_interleave(torch.arange(len(picks)), count_S), count_S


def _sums(loss_MK: torch.Tensor, sample_M: torch.Tensor, n: int) -> torch.Tensor:
    return torch.zeros(n, loss_MK.shape[1], dtype=torch.float64).index_add_(0, sample_M, loss_MK.double())


def expert_losses(experts: list[ExpertHead], buf: TrainingBuffer, rows_S: list[torch.Tensor], clamp_px: float,
                  cells: int, seed: int = 0, bf16: bool | None = None, chunk: int = 65536) -> torch.Tensor:
    """(S, K) mean reprojection loss of each expert on (a sample of ``cells`` of) each sample's cells;
    ``inf`` where a sample has no cells."""
    r_M, sample_M, count_S = _flatten(sample_cells(rows_S, cells, seed))
    sum_SK = _sums(cell_losses(experts, buf, r_M, clamp_px, resolve_bf16(bf16), chunk), sample_M, len(count_S))
    out = (sum_SK / count_S.clamp(min=1)[:, None]).float()
    out[count_S == 0] = float("inf")
    return out


def _best_live(loss_sCK: torch.Tensor, valid_sC: torch.Tensor, live_sK: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each sample's live expert with the lowest mean loss over its valid cells (s,), the losses with the
    invalid cells and dead experts zeroed (s, C, K, float64) and the valid cells' count (s, 1)."""
    n_s1 = valid_sC.sum(dim=1, keepdim=True).clamp(min=1).double()
    l_sCK = torch.where(valid_sC[:, :, None] & live_sK[:, None, :], loss_sCK, 0).double()
    return torch.where(live_sK, l_sCK.sum(dim=1) / n_s1, float("inf")).argmin(dim=1), l_sCK, n_s1


def _contenders(loss_sCK: torch.Tensor, valid_sC: torch.Tensor, live_sK: torch.Tensor, z: float) -> torch.Tensor:
    """(s, K) bool: the live experts whose mean loss over a sample's valid cells is within ``z`` standard
    errors of the best live one's, the best included. The test is paired (each cell's loss minus the best
    expert's on it), so how hard the cells are cancels. ``loss_sCK``: every live expert read on every valid
    cell."""
    best_s, l_sCK, n_s1 = _best_live(loss_sCK, valid_sC, live_sK)
    best_sC1 = l_sCK.gather(2, best_s[:, None, None].expand(-1, l_sCK.shape[1], 1))
    diff_sCK = torch.where(valid_sC[:, :, None], l_sCK - best_sC1, 0)
    dmean_sK = diff_sCK.sum(dim=1) / n_s1
    dvar_sK = ((diff_sCK ** 2).sum(dim=1) / n_s1 - dmean_sK ** 2).clamp(min=0) * n_s1 / (n_s1 - 1).clamp(min=1)
    close_sK = live_sK & (dmean_sK <= z * (dvar_sK / n_s1).sqrt())
    close_sK[torch.arange(len(best_s)), best_s] = True
    return close_sK


def expert_targets(experts: list[ExpertHead], buf: TrainingBuffer, rows_S: list[torch.Tensor], clamp_px: float,
                   cells: int, seed: int = 0, bf16: bool | None = None, first: int = 16, z: float = 3.0,
                   chunk: int = 65536) -> torch.Tensor:
    """(S,) ``expert_losses(...).argmin(1)`` read in rounds (module docstring): every expert on the first
    ``first`` of each sample's ``cells`` sampled cells, then twice as many cells per round for the open
    samples' contenders (within ``z`` standard errors of the best). ``z`` = inf: the reference's answer
    everywhere; 0: the argmin over the first cells; ``first`` >= ``cells``: the reference, in one round. A
    sample without cells gets expert 0, as the reference's all-``inf`` row does. Memory: S x cells x K
    floats (5770 x 128 x 4: 12 MB)."""
    bf16, first = resolve_bf16(bf16), max(1, first)
    picks = sample_cells(rows_S, cells, seed)
    S, K = len(picks), len(experts)
    count_S = torch.tensor([len(p) for p in picks], dtype=torch.long)
    C = int(count_S.max()) if S else 0
    rows_SC = torch.zeros(S, C, dtype=torch.long)
    valid_SC = torch.arange(C)[None, :] < count_S[:, None]
    if S:
        rows_SC[valid_SC] = torch.cat(picks)
    loss_SCK = torch.zeros(S, C, K)
    live_SK = torch.ones(S, K, dtype=torch.bool)
    read, reads = 0, 0
    while read < C:
        open_S = (live_SK.sum(dim=1) > 1) & (count_S > read)
        if not open_S.any():
            break
        upto = min(C, first if read == 0 else 2 * read)
        new_SC = valid_SC & open_S[:, None] & (torch.arange(C) >= read)[None, :] & (torch.arange(C) < upto)[None, :]
        todo = [torch.nonzero(new_SC & live_SK[:, k, None]) for k in range(K)]
        with Progress(f"gate targets ({upto} cells)", sum(len(t) for t in todo)) as bar:
            done = 0
            for k, sc in enumerate(todo):
                loss_SCK[sc[:, 0], sc[:, 1], k] = _expert_cell_losses(experts[k], buf, rows_SC[sc[:, 0], sc[:, 1]],
                                                                      clamp_px, bf16, chunk, bar, done)
                done += len(sc)
        reads += done
        read = upto
        idx = torch.nonzero(open_S).squeeze(1)
        live_SK[idx] = _contenders(loss_SCK[idx, :read], valid_SC[idx, :read], live_SK[idx], z)
    # the answer: the best live expert over the cells read (all a sample's cells, unless one was left)
    best_S = _best_live(loss_SCK, valid_SC, live_SK)[0]
    total = int(count_S.sum()) * K
    log.info("gate targets: %d of the reference's %d expert-cell losses (%.0f %%); %d of %d samples close to the "
             "end of their cells", reads, total, 100 * reads / max(1, total), int((live_SK.sum(dim=1) > 1).sum()), S)
    return best_S
