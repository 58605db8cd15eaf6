"""Visual words over the frozen encoder's cell features, and VLAD: the gate's image embedding.

A codebook of W unit vectors (spherical k-means of the mapping buffer's unit features) partitions feature
space; VLAD sums each cell's residual to its nearest word, so the embedding says *which* textures an image
shows and how they deviate, not only the average cell (per-channel mean and std). Default town, K = 4 map,
120 queries, gates trained on the same samples and targets, 3 seeds (scripts/gate_embedding_study.py,
docs/results/gate_embedding_study_default.txt): queries routed to an expert that puts them within
25 cm / 2 deg 92.5 % on mean/std, 99.7 % on VLAD with 32 words."""
from __future__ import annotations

import torch
import torch.nn.functional as F


@torch.no_grad()
def visual_words(feats_NC: torch.Tensor, words: int, seed: int = 0, samples: int = 200_000,
                 iterations: int = 30) -> torch.Tensor:
    """(W, C) float32 unit codebook: spherical k-means (cosine assignment, normalised means) of up to
    ``samples`` of the rows of ``feats_NC``, seeded k-means++-style (each next word drawn with probability
    proportional to the cosine distance to the nearest word so far: random rows leave whole clusters
    wordless). A word no sample picks keeps its place. Deterministic for a seed."""
    gen = torch.Generator().manual_seed(seed)
    x_NC = F.normalize(feats_NC[torch.randperm(len(feats_NC), generator=gen)[:samples]].float(), dim=1)
    if len(x_NC) < words:
        raise ValueError(f"{words} visual words need at least as many features, got {len(x_NC)}")
    first = int(torch.randint(len(x_NC), (1,), generator=gen))
    words_WC = x_NC[first:first + 1].clone()
    dist_N = (1 - x_NC @ words_WC[0]).clamp(min=0)
    for _ in range(1, words):
        pick = int(torch.multinomial(dist_N, 1, generator=gen)) if dist_N.sum() > 0 else int(
            torch.randint(len(x_NC), (1,), generator=gen))
        words_WC = torch.cat([words_WC, x_NC[pick:pick + 1]])
        dist_N = torch.minimum(dist_N, (1 - x_NC @ x_NC[pick]).clamp(min=0))
    for _ in range(iterations):
        a_N = (x_NC @ words_WC.T).argmax(dim=1)
        sum_WC = torch.zeros_like(words_WC).index_add_(0, a_N, x_NC)
        used_W = torch.bincount(a_N, minlength=words) > 0
        words_WC[used_W] = F.normalize(sum_WC[used_W], dim=1)
    return words_WC


def vlad(feats_NC: torch.Tensor, words_WC: torch.Tensor) -> torch.Tensor:
    """(W * C,) VLAD of N cell features: per word, the sum of the residuals (unit feature - word) of the
    cells nearest it, each word's sum L2-normalised (intra-normalisation: no word's burst of cells
    dominates), then the whole vector. A word no cell picks contributes zeros."""
    x_NC = F.normalize(feats_NC.float(), dim=1)
    a_N = (x_NC @ words_WC.T).argmax(dim=1)
    v_WC = torch.zeros_like(words_WC).index_add_(0, a_N, x_NC - words_WC[a_N])
    return F.normalize(F.normalize(v_WC, dim=1).reshape(-1), dim=0)
