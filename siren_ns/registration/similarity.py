"""Feature-space similarity between two maps' Gaussians, in chunks: never an N×M matrix in memory.

In 64–512 dimensions a KD-tree does not beat brute force, so this is chunked matrix products that yield the k
best partners in each direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class TopK:
    sims: Tensor
    """[N, k] cosine similarities, descending."""
    idx: Tensor
    """[N, k] indices into the other map's rows."""


def normalise_features(source: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Unit features after removing the mean feature of both maps together.

    Learned dense features share a strong common direction (XFeat's, CLIP's); left in, it makes every cosine
    high and the similarity ranking flat. source: [N, D], target: [M, D] -> float32 [N, D], [M, D]
    """
    s, t = source.float(), target.float()
    mean = (s.sum(0) + t.sum(0)) / (len(s) + len(t))
    return torch.nn.functional.normalize(s - mean, dim=-1), torch.nn.functional.normalize(t - mean, dim=-1)


def _top_k_rows(a: Tensor, b: Tensor, k: int, chunk: int) -> TopK:
    sims, idx = [], []
    for i in range(0, len(a), chunk):
        v, j = torch.topk(a[i:i + chunk] @ b.T, k, dim=1)
        sims.append(v)
        idx.append(j)
    return TopK(torch.cat(sims), torch.cat(idx))


def mutual_top_k(a: Tensor, b: Tensor, k: int, chunk: int = 2048) -> tuple[TopK, TopK]:
    """The k most similar rows of b for each row of a, and of a for each row of b.

    One chunked pass per direction: a top-k along contiguous rows, twice, is faster on the CPU than one pass
    whose second top-k runs down the chunk's columns, though it computes every similarity twice (25k×27k
    64-d features, k = 16, 2 cores, best of 3 interleaved runs: 7.5 s against 9.6 s).
    a: [N, D], b: [M, D] unit -> (a→b [N, k], b→a [M, k])
    """
    return _top_k_rows(a, b, min(k, len(b)), chunk), _top_k_rows(b, a, min(k, len(a)), chunk)


def crowd(a: Tensor, b_sample: Tensor, best: Tensor, margin: float, chunk: int = 4096) -> Tensor:
    """Fraction of b (estimated on a random sample of its rows) within `margin` of each row's best cosine.

    It says how ambiguous the best match is: a floor-like feature has thousands of equally good partners, a
    distinctive one a handful. a: [N, D], b_sample: [S, D] unit, best: [N] -> [N]
    """
    out = torch.empty(len(a))
    for i in range(0, len(a), chunk):
        out[i:i + chunk] = (a[i:i + chunk] @ b_sample.T >= (best[i:i + chunk] - margin)[:, None]).float().mean(1)
    return out
