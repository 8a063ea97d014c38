"""Semantic correspondences between the selected Gaussians of two maps (shared/SIREN.md §2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from siren_ns.registration.similarity import TopK


@dataclass
class MatchConfig:
    """How each selected Gaussian is paired with the other map's."""

    per_source: int = 3
    """M: partners sampled for each source Gaussian."""
    candidates: int = 16
    """Partners are sampled among this many most similar Gaussians of the other map..."""
    search_dims: int = 64
    """Features wider than this (CLIP's 512) are searched in this many principal directions of both maps'
    features first, then the `shortlist`·`candidates` best there ranked by their exact cosine: 30k×30k
    512-d features with low-rank structure, 2 cores: 10.9 s instead of 24.4 s, the same 16 partners for
    every row checked. 0: exact search at any width. xfeat's 64-d features are searched exactly."""
    shortlist: int = 2
    """See `search_dims`."""
    max_distance: float = 0.05
    """...that are also within this cosine distance of the best one."""
    sampling: Literal["uniform", "similarity"] = "similarity"
    """Sample partners uniformly, or with probability proportional to cosine similarity."""
    reverse: bool = True
    """Also match target to source (duplicate pairs are dropped)."""
    fpfh_weight: float = 0.0
    """Weight of FPFH geometric descriptors (open3d, radii relative to each map's extent) mixed into the
    features before matching; 0 = semantic features only."""
    fpfh_radius: float = 0.05
    """FPFH feature radius, as a fraction of each map's robust extent."""


@dataclass
class Matches:
    source: Tensor
    """[E] rows of the source candidates."""
    target: Tensor
    """[E] rows of the target candidates."""
    weight: Tensor
    """[E] cosine similarity clamped at 0."""


def _sample_partners(cand: TopK, rows: Tensor, allowed: Tensor, cfg: MatchConfig, g: torch.Generator):
    """Partners for `rows` sampled from their candidate lists, among `allowed` partners within the distance."""
    sims, idx = cand.sims[rows], cand.idx[rows]
    ok = allowed[idx]
    best = torch.where(ok, sims, torch.full_like(sims, -2.0)).amax(1, keepdim=True)
    eligible = ok & (sims >= best - cfg.max_distance)
    p = (sims.clamp_min(1e-6) if cfg.sampling == "similarity" else torch.ones_like(sims)) * eligible
    has = eligible.any(1)
    rows, sims, idx, eligible, p = rows[has], sims[has], idx[has], eligible[has], p[has]
    m = min(cfg.per_source, sims.shape[1])
    pick = torch.multinomial(p, m, replacement=False, generator=g)
    chosen = torch.gather(eligible, 1, pick)  # rows with fewer than m eligible partners draw some zeros
    r = rows[:, None].expand_as(pick)
    return r[chosen], torch.gather(idx, 1, pick)[chosen], torch.gather(sims, 1, pick)[chosen].clamp_min(0)


def match(source_to_target: TopK, target_to_source: TopK, source_selected: Tensor, target_selected: Tensor,
          cfg: MatchConfig, generator: torch.Generator) -> Matches:
    """Pairs between selected Gaussians, drawn from precomputed candidate lists (`mutual_top_k`).

    source_to_target: [N, k], target_to_source: [M, k]; source_selected: [N] bool, target_selected: [M] bool.
    """
    i, j, w = _sample_partners(source_to_target, torch.nonzero(source_selected).squeeze(-1), target_selected,
                               cfg, generator)
    if cfg.reverse:
        j2, i2, w2 = _sample_partners(target_to_source, torch.nonzero(target_selected).squeeze(-1),
                                      source_selected, cfg, generator)
        i, j, w = torch.cat((i, i2)), torch.cat((j, j2)), torch.cat((w, w2))
        key, first = torch.unique(i * len(target_selected) + j, return_inverse=True)
        keep = torch.zeros(len(key), dtype=torch.long).scatter_reduce(
            0, first, torch.arange(len(i)), "amin", include_self=False)
        i, j, w = i[keep], j[keep], w[keep]
    return Matches(i, j, w)


def fpfh_descriptors(points: Tensor, radius: float) -> Tensor:
    """FPFH (open3d) at each point, L2-normalised. points: [N, 3] -> [N, 33]"""
    import numpy as np
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.double().numpy()))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius / 2.5, max_nn=30))
    f = o3d.pipelines.registration.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=100))
    return torch.nn.functional.normalize(torch.from_numpy(np.asarray(f.data).T.copy()).float(), dim=-1)
