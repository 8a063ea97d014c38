"""LERF relevancy of features to a text query, and PCA colours for looking at features without text."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

CANONICAL_NEGATIVES = ("object", "things", "stuff", "texture")
"""LERF's canonical negative phrases."""


def relevancy(features: Tensor, query: Tensor, negatives: Tensor, temperature: float = 10.0) -> Tensor:
    """LERF relevancy: min over negatives k of softmax(t·[cos(f, q), cos(f, n_k)])[0].

    features: [..., D] (normalised here); query: [D]; negatives: [K, D]; t: inverse temperature
    (LERF: 10). Returns [...] in (0, 1); 0.5 means the query is as close as the nearest negative.
    """
    if negatives.ndim != 2 or negatives.shape[0] == 0:
        raise ValueError(f"negatives must be [K, D] with K >= 1, got {tuple(negatives.shape)}")
    f = F.normalize(features.float(), dim=-1)
    q = F.normalize(query.float().reshape(-1), dim=0).to(f.device)
    n = F.normalize(negatives.float(), dim=-1).to(f.device)
    cos_q = f @ q  # [...]
    cos_n = f @ n.T  # [..., K]
    # softmax over the pair [a, b], first entry = sigmoid(a - b)
    score = torch.sigmoid(temperature * (cos_q[..., None] - cos_n))
    return score.min(dim=-1).values


def text_relevancy(encoder, features: Tensor, query: str, negatives: Sequence[str] = CANONICAL_NEGATIVES, temperature: float = 10.0) -> Tensor:
    """`relevancy` of features [..., D] to the text `query`, both embedded by `encoder` (needs a text tower)."""
    emb = encoder.encode_text([query, *negatives]).to(features.device)
    return relevancy(features, emb[0], emb[1:], temperature)


@dataclass
class PCAColors:
    """A fitted 3-component PCA of features mapped to RGB; call it on [N, D] features to get [N, 3]."""

    mean: Tensor
    """[D] mean of the fitted features."""
    components: Tensor
    """[3, D] principal directions (sign fixed: the largest-magnitude loading of each is positive)."""
    lo: Tensor
    """[3] 1st percentile of the fitted projections (maps to 0)."""
    hi: Tensor
    """[3] 99th percentile of the fitted projections (maps to 1)."""

    def __call__(self, features: Tensor) -> Tensor:
        """features: [N, D] -> colours [N, 3] in [0, 1]."""
        f = F.normalize(features.float(), dim=-1).to(self.mean.device)
        proj = (f - self.mean) @ self.components.T
        return ((proj - self.lo) / (self.hi - self.lo).clamp_min(1e-8)).clamp(0, 1)


def fit_pca_colors(features: Tensor, max_fit: int = 20000, seed: int = 0) -> PCAColors:
    """Fit `PCAColors` on (a seeded subsample of at most `max_fit` rows of) features [N, D], D >= 1.
    Fit once and apply to several images or maps to colour them consistently."""
    f = F.normalize(features.float().reshape(-1, features.shape[-1]), dim=-1)
    if f.shape[0] > max_fit:
        g = torch.Generator().manual_seed(seed)
        f = f[torch.randperm(f.shape[0], generator=g)[:max_fit].to(f.device)]
    mean = f.mean(0)
    x = f - mean
    _, _, Vh = torch.linalg.svd(x, full_matrices=False)
    comps = torch.zeros(3, f.shape[1], dtype=f.dtype, device=f.device)
    k = min(3, Vh.shape[0])
    comps[:k] = Vh[:k]
    # SVD leaves each component's sign arbitrary: fix it so colours do not flip between runs.
    idx = comps.abs().argmax(dim=1)
    sign = torch.sign(comps.gather(1, idx[:, None])).squeeze(1)
    comps = comps * torch.where(sign == 0, torch.ones_like(sign), sign)[:, None]
    proj = x @ comps.T
    lo = torch.quantile(proj, 0.01, dim=0)
    hi = torch.quantile(proj, 0.99, dim=0)
    return PCAColors(mean=mean, components=comps, lo=lo, hi=hi)


def pca_colors(features: Tensor, max_fit: int = 20000, seed: int = 0) -> Tensor:
    """features: [N, D] -> [N, 3] in [0, 1]: the first three principal components as RGB, fitted
    on a subsample, robustly scaled (1st–99th percentile), with a deterministic sign."""
    return fit_pca_colors(features, max_fit, seed)(features)
