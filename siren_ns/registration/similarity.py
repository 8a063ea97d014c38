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


def _top_k_rows_reranked(a: Tensor, b: Tensor, a_low: Tensor, b_low: Tensor, k: int, shortlist: int,
                         chunk: int, rerank_rows: int = 256) -> TopK:
    """Each row's `shortlist` best rows of b by the low-dimensional product, then the k best of those by the
    exact cosine."""
    sims, idx = [], []
    for i in range(0, len(a), chunk):
        _, cand = torch.topk(a_low[i:i + chunk] @ b_low.T, shortlist, dim=1)
        for r in range(0, len(cand), rerank_rows):
            c = cand[r:r + rerank_rows]
            exact = torch.einsum("nd,nkd->nk", a[i + r:i + r + len(c)], b[c])
            v, j = torch.topk(exact, k, dim=1)
            sims.append(v)
            idx.append(torch.gather(c, 1, j))
    return TopK(torch.cat(sims), torch.cat(idx))


def principal_directions(a: Tensor, b: Tensor, dims: int, sample: int = 8192) -> Tensor:
    """The `dims` leading principal directions of the rows of a and b together (an evenly spaced sample of
    at most `sample` rows of each, centred): [dims, D]."""
    rows = [x[torch.linspace(0, len(x) - 1, min(sample, len(x)), device=x.device).long()] for x in (a, b)]
    X = torch.cat(rows).float()
    return torch.linalg.svd(X - X.mean(0), full_matrices=False)[2][:dims]


def mutual_top_k(a: Tensor, b: Tensor, k: int, chunk: int = 2048, search_dims: int = 0,
                 shortlist: int = 2) -> tuple[TopK, TopK]:
    """The k most similar rows of b for each row of a, and of a for each row of b.

    One chunked pass per direction: a top-k along contiguous rows, twice, is faster on the CPU than one pass
    whose second top-k runs down the chunk's columns, though it computes every similarity twice (25k×27k
    64-d features, k = 16, 2 cores, best of 3 interleaved runs: 7.5 s against 9.6 s).

    search_dims: features wider than this are compared in their `search_dims` principal directions first;
    the `shortlist`·k best there are ranked by their exact cosine (sims are exact; a partner is missed only
    where the subspace ranks it below the shortlist). 0: exact search at any width.
    a: [N, D], b: [M, D] unit -> (a→b [N, k], b→a [M, k])
    """
    k_ab, k_ba = min(k, len(b)), min(k, len(a))
    if not 0 < search_dims < a.shape[1]:
        return _top_k_rows(a, b, k_ab, chunk), _top_k_rows(b, a, k_ba, chunk)
    V = principal_directions(a, b, search_dims)
    a_low, b_low = a @ V.T, b @ V.T
    return (_top_k_rows_reranked(a, b, a_low, b_low, k_ab, min(shortlist * k, len(b)), chunk),
            _top_k_rows_reranked(b, a, b_low, a_low, k_ba, min(shortlist * k, len(a)), chunk))


def crowd(a: Tensor, b_sample: Tensor, best: Tensor, margin: float, chunk: int = 4096) -> Tensor:
    """Fraction of b (estimated on a random sample of its rows) within `margin` of each row's best cosine.

    It says how ambiguous the best match is: a floor-like feature has thousands of equally good partners, a
    distinctive one a handful. a: [N, D], b_sample: [S, D] unit, best: [N] -> [N]
    """
    out = torch.empty(len(a))
    for i in range(0, len(a), chunk):
        out[i:i + chunk] = (a[i:i + chunk] @ b_sample.T >= (best[i:i + chunk] - margin)[:, None]).float().mean(1)
    return out
