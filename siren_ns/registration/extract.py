"""Selecting the feature-rich Gaussians of each map (shared/SIREN.md §2): the semantic submaps P and Q."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap, robust_box
from siren_ns.registration.similarity import TopK, crowd


@dataclass
class ExtractConfig:
    """Which Gaussians take part in matching."""

    min_opacity: float = 0.3
    """Gaussians less opaque than this are left out (floaters and fog are mostly faint)."""
    max_scale_percentile: float = 98.0
    """Gaussians whose largest axis is above this percentile of the map's are left out (huge blobs)."""
    max_gaussians: int = 30_000
    """At most this many Gaussians per map after the filters (a seeded random subset); bounds the time of the
    polish and of the geometric route."""
    match_gaussians: int = 15_000
    """At most this many of them (a seeded random subset) take part in the feature similarity pass, the selection
    and the matching, whose time grows with the product of the two maps' counts; the polish refines on all."""
    queries: tuple[str, ...] = ()
    """Text queries (needs an encoder with a text tower): keep Gaussians relevant to any of them."""
    query_threshold: float = 0.55
    """LERF relevancy above which a Gaussian is relevant to a query."""
    crowd_margin: float = 0.05
    """Automatic rule: cosine margin below the best cross-map match within which partners count as equally good."""
    keep_fraction: float = 0.4
    """Automatic rule: keep this fraction of each map's filtered Gaussians, the least ambiguous among those whose
    best cross-map cosine is above the median."""
    inflate_radius: float = 0.0
    """Add Gaussians within this distance (fraction of the map's robust extent) of a selected one; 0 = off."""
    deflate_neighbours: int = 0
    """Statistical outlier removal with this many neighbours (0 = off): drop selected Gaussians whose mean
    neighbour distance is above the mean by `deflate_std_ratio` standard deviations."""
    deflate_std_ratio: float = 2.0
    """See `deflate_neighbours`."""


@dataclass
class Selection:
    source: Tensor
    """[n] bool over the source candidates (`prefilter`'s rows)."""
    target: Tensor
    """[m] bool over the target candidates."""
    rule: str
    """Which rule selected them, in words, for the result file."""


def prefilter(gmap: GaussianMap, cfg: ExtractConfig, generator: torch.Generator) -> Tensor:
    """Indices of Gaussians that pass the opacity and size filters, at most `max_gaussians` of them."""
    ok = gmap.finite_mask() & (gmap.opacities >= cfg.min_opacity)
    size = gmap.log_scales.amax(-1)
    if ok.any():
        ok &= size <= torch.quantile(size[ok].float(), cfg.max_scale_percentile / 100)
    idx = torch.nonzero(ok).squeeze(-1)
    if len(idx) > cfg.max_gaussians:
        idx = idx[torch.randperm(len(idx), generator=generator)[:cfg.max_gaussians]].sort().values
    return idx


def match_subset(idx: Tensor, cfg: ExtractConfig, generator: torch.Generator) -> Tensor:
    """At most `match_gaussians` of the candidate indices `idx` [n] (a seeded random subset, in order)."""
    if len(idx) <= cfg.match_gaussians:
        return idx
    return idx[torch.randperm(len(idx), generator=generator)[:cfg.match_gaussians].sort().values]


def _auto_pick(a: Tensor, b: Tensor, a_to_b: TopK, cfg: ExtractConfig, g: torch.Generator) -> Tensor:
    """Best cross-map cosine above the median, then the `keep_fraction` least crowded. -> [len(a)] bool"""
    best = a_to_b.sims[:, 0]
    sample = b[torch.randperm(len(b), generator=g)[:4096]]
    above = best >= best.median()  # only these can be picked: their crowd alone is measured
    amb = torch.full_like(best, float("inf"))
    amb[above] = crowd(a[above], sample, best[above], cfg.crowd_margin)
    order = torch.argsort(amb, stable=True)[: max(1, int(cfg.keep_fraction * len(a)))]
    keep = torch.zeros(len(a), dtype=torch.bool)
    keep[order[torch.isfinite(amb[order])]] = True
    return keep


def _inflate(means: Tensor, keep: Tensor, radius: float) -> Tensor:
    from scipy.spatial import cKDTree

    if not keep.any():
        return keep
    d, _ = cKDTree(means[keep].double().numpy()).query(means.double().numpy(), k=1, distance_upper_bound=radius)
    return keep | torch.from_numpy(d < radius)


def _deflate(means: Tensor, keep: Tensor, k: int, std_ratio: float) -> Tensor:
    from scipy.spatial import cKDTree

    if int(keep.sum()) <= k + 1:
        return keep
    pts = means[keep].double().numpy()
    d, _ = cKDTree(pts).query(pts, k=k + 1)
    mean_d = torch.from_numpy(d[:, 1:].mean(1))
    out = keep.clone()
    out[keep] = mean_d <= mean_d.mean() + std_ratio * mean_d.std()
    return out


def select_gaussians(means_s: Tensor, means_t: Tensor, fs: Tensor, ft: Tensor, s_to_t: TopK, t_to_s: TopK,
                     cfg: ExtractConfig, generator: torch.Generator,
                     relevancy: tuple[Tensor, Tensor] | None = None) -> Selection:
    """The candidates of both maps that take part in matching.

    means_*: [n, 3] / [m, 3] candidate centres; fs, ft: unit features [n, D], [m, D]; s_to_t, t_to_s: their
    `mutual_top_k`. relevancy: with `queries`, each candidate's highest relevancy to them ([n], [m] in [0, 1],
    from the encoder's text tower on the raw features).
    """
    if cfg.queries:
        if relevancy is None:
            raise ValueError("text queries need an encoder with a text tower")
        keep_s = relevancy[0] >= cfg.query_threshold
        keep_t = relevancy[1] >= cfg.query_threshold
        rule = f"text queries {list(cfg.queries)}: LERF relevancy >= {cfg.query_threshold}"
    else:
        keep_s = _auto_pick(fs, ft, s_to_t, cfg, generator)
        keep_t = _auto_pick(ft, fs, t_to_s, cfg, generator)
        rule = (f"automatic: best cross-map cosine above the median, then the {cfg.keep_fraction:.0%} least "
                f"ambiguous (fewest partners within {cfg.crowd_margin} of the best)")
    if cfg.inflate_radius > 0:
        for_s, for_t = robust_box(means_s), robust_box(means_t)
        keep_s = _inflate(means_s, keep_s, cfg.inflate_radius * (for_s[1] - for_s[0]).norm().item())
        keep_t = _inflate(means_t, keep_t, cfg.inflate_radius * (for_t[1] - for_t[0]).norm().item())
        rule += f"; inflated by {cfg.inflate_radius} of the extent"
    if cfg.deflate_neighbours > 0:
        keep_s = _deflate(means_s, keep_s, cfg.deflate_neighbours, cfg.deflate_std_ratio)
        keep_t = _deflate(means_t, keep_t, cfg.deflate_neighbours, cfg.deflate_std_ratio)
        rule += f"; outliers removed ({cfg.deflate_neighbours} neighbours, {cfg.deflate_std_ratio} std)"
    return Selection(keep_s, keep_t, rule)
