"""Feature-space similarity between two maps' Gaussians, in chunks: never an N×M matrix in memory.

In 64–512 dimensions a KD-tree does not beat brute force, so this is one pass of chunked matrix products
that yields the k best partners in both directions at once.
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


def mutual_top_k(a: Tensor, b: Tensor, k: int, chunk: int = 2048) -> tuple[TopK, TopK]:
    """The k most similar rows of b for each row of a, and of a for each row of b, in one pass.

    a: [N, D], b: [M, D] unit -> (a→b [N, k], b→a [M, k])
    """
    ka, kb = min(k, len(b)), min(k, len(a))
    a_sims, a_idx = [], []
    b_sims = torch.full((kb, len(b)), -2.0)
    b_idx = torch.zeros((kb, len(b)), dtype=torch.long)
    for i in range(0, len(a), chunk):
        sims = a[i:i + chunk] @ b.T
        v, j = torch.topk(sims, ka, dim=1)
        a_sims.append(v)
        a_idx.append(j)
        vc, jc = torch.topk(sims, min(kb, sims.shape[0]), dim=0)
        both_v, both_j = torch.cat((b_sims, vc)), torch.cat((b_idx, jc + i))
        top = torch.topk(both_v, kb, dim=0).indices
        b_sims, b_idx = torch.gather(both_v, 0, top), torch.gather(both_j, 0, top)
    return TopK(torch.cat(a_sims), torch.cat(a_idx)), TopK(b_sims.T.contiguous(), b_idx.T.contiguous())


def crowd(a: Tensor, b_sample: Tensor, best: Tensor, margin: float, chunk: int = 4096) -> Tensor:
    """Fraction of b (estimated on a random sample of its rows) within `margin` of each row's best cosine.

    It says how ambiguous the best match is: a floor-like feature has thousands of equally good partners, a
    distinctive one a handful. a: [N, D], b_sample: [S, D] unit, best: [N] -> [N]
    """
    out = torch.empty(len(a))
    for i in range(0, len(a), chunk):
        out[i:i + chunk] = (a[i:i + chunk] @ b_sample.T >= (best[i:i + chunk] - margin)[:, None]).float().mean(1)
    return out
