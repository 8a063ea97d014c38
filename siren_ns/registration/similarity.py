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


GROUP = 64
"""Columns per group of `top_k_grouped` in the similarity pass (32–256 cost about the same; 16 twice as much)."""


def top_k_grouped(x: Tensor, k: int, group: int = 64) -> tuple[Tensor, Tensor]:
    """`torch.topk(x, k, dim=1)`, found through the maxima of groups of `group` columns: the same values and,
    on the CPU, the same indices.

    Each of a row's k largest entries lies in one of its k groups with the largest maxima (were one outside
    them, those k maxima and it would be k + 1 entries at least as large), so the top-k runs over the k·group
    gathered entries instead of all M. Where the k + 1 best gathered values, or the k-th and (k+1)-th group
    maxima, hold a tie, the gathered entries need not give torch.topk's choice among equal values (it
    depends on where in the row they stand): those rows are redone by torch.topk on the whole row, which
    treats each row alone. Every other row has one answer. On 2048×30000 floats, 2 cores: 0.038 s against
    torch.topk's 0.087 s.
    x: [N, M] (M a multiple of `group`, else padded with -inf in a copy) -> (values [N, k], indices [N, k])"""
    n, m = x.shape
    if m <= 2 * k * group:  # too few groups to save anything
        return torch.topk(x, k, dim=1)
    if m % group:  # a copy: the similarity pass writes its products padded
        x = torch.cat((x, x.new_full((n, -m % group), float("-inf"))), 1)
        n, m = x.shape
    xg = x.view(n, m // group, group)
    gv, top = torch.topk(xg.amax(2), k + 1, dim=1)
    top = top[:, :k].sort(1).values  # [N, k] groups, ascending
    vals = torch.gather(xg, 1, top[:, :, None].expand(n, k, group)).reshape(n, k * group)
    v, j = torch.topk(vals, k + 1, dim=1)
    idx = torch.gather(top, 1, j[:, :k] // group) * group + j[:, :k] % group
    # A tie among the k + 1 best gathered values, or between the k-th and (k+1)-th group maxima (an entry left
    # outside may equal the k-th value).
    tied = (v[:, 1:] == v[:, :-1]).any(1) | (gv[:, k - 1] == gv[:, k])
    v = v[:, :k].contiguous()
    if tied.any():
        rows = torch.nonzero(tied).squeeze(1)
        v[rows], idx[rows] = torch.topk(x[rows], k, dim=1)
    return v, idx


def _products(a: Tensor, b: Tensor, chunk: int, group: int = 1):
    """(start row, a[start:start + chunk] @ b.T) for each chunk of a's rows, written into one reused buffer:
    a fresh [chunk, M] product per chunk spends as much time in page faults as in the product (2048×30000
    floats, 2 cores: 0.19 s against 0.12 s). The buffer is overwritten by the next chunk. Its columns are
    padded with -inf to a multiple of `group`.
    a: [N, D], b: [M, D] -> yields (int, [n, M padded])"""
    pad = -len(b) % group
    bT = torch.cat((b, b.new_zeros(pad, b.shape[1]))).T.contiguous()
    buf = torch.empty(min(chunk, len(a)), len(b) + pad, dtype=torch.result_type(a, b), device=a.device)
    for i in range(0, len(a), chunk):
        out = buf[:min(chunk, len(a) - i)]
        torch.mm(a[i:i + chunk], bT, out=out)
        if pad:
            out[:, len(b):] = float("-inf")
        yield i, out


def _top_k_rows(a: Tensor, b: Tensor, k: int, chunk: int) -> TopK:
    sims = torch.empty(len(a), k, dtype=torch.result_type(a, b), device=a.device)
    idx = torch.empty(len(a), k, dtype=torch.long, device=a.device)
    for i, prod in _products(a, b, chunk, GROUP):
        sims[i:i + len(prod)], idx[i:i + len(prod)] = top_k_grouped(prod, k, GROUP)
    return TopK(sims, idx)


def _top_k_rows_reranked(a: Tensor, b: Tensor, a_low: Tensor, b_low: Tensor, k: int, shortlist: int,
                         chunk: int, rerank_rows: int = 256) -> TopK:
    """Each row's `shortlist` best rows of b by the low-dimensional product, then the k best of those by the
    exact cosine."""
    sims, idx = [], []
    for i, prod in _products(a_low, b_low, chunk, GROUP):
        _, cand = top_k_grouped(prod, shortlist, GROUP)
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
    out = torch.empty(len(a), device=a.device)
    near = torch.empty(min(chunk, len(a)), len(b_sample), dtype=torch.bool, device=a.device)
    for i, prod in _products(a, b_sample, chunk):
        # A count over S in int32 (a bool sum counts in int64, at twice the time), divided by S: the mean of the
        # 0/1 floats, exactly.
        m = torch.ge(prod, (best[i:i + len(prod)] - margin)[:, None], out=near[:len(prod)])
        out[i:i + len(prod)] = m.sum(1, dtype=torch.int32) / prod.shape[1]
    return out
