"""A map's content region. Trainers that start from random points (nerfstudio's splatfacto without SfM points)
leave a sparse shell of background Gaussians around the scene, out to several times the cameras' distance.
Registered whole, such a map has a robust box several times its scene's, so every tolerance scaled by the
extent (inlier thresholds, coverage voxels, view distances) is that much coarser, and lifting's planned views
see the scene small. Densification packs small Gaussians where the scene was photographed: whether a map has
such a shell is told by the box of its densely packed Gaussians, and the scene's box is that of its smaller
half."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap, robust_box


@dataclass
class ContentConfig:
    """Registering each map's content region only (fusion keeps every Gaussian)."""

    enabled: bool = True
    """Crop a map to its content box when a sparse shell surrounds it (--content.no-enabled: register every
    Gaussian)."""
    neighbours: int = 8
    """A Gaussian's packing: the distance to its this-many-th nearest neighbour."""
    dense_factor: float = 3.0
    """Gaussians packed at most this many times the map's first quartile of that distance are dense."""
    size_quantile: float = 0.5
    """The content box is that of the Gaussians whose largest axis is at most this quantile of the map's."""
    percentile: float = 2.0
    """Boxes span these percentiles of their Gaussians' positions (per axis, both ends)."""
    margin: float = 0.0
    """The content box is enlarged by this fraction of its size on each side."""
    max_extent_ratio: float = 0.7
    """Crop only when the box of the densely packed Gaussians, enlarged by a tenth on each side, is under this
    fraction of the map's robust box across (nerfstudio's stock splatfacto trained on a GPU, fox capture: 0.54
    and 0.57; generated easy and hard suites, seeds 0–9: 0.86–1.13; semantic-splatfacto runs from triangulated
    points: 1.08; the stock maps cropped to their content: 0.74)."""
    max_points: int = 200_000
    """The packing is measured on a seeded subset of at most this many Gaussians (bounds the time)."""


def dense_extent_ratio(gmap: GaussianMap, cfg: ContentConfig) -> float:
    """The diagonal of the box of the map's densely packed Gaussians (enlarged by a tenth on each side) over
    that of its robust box: well under 1 when a sparse shell surrounds the scene."""
    from scipy.spatial import cKDTree

    means = gmap.means[gmap.finite_mask()].double().cpu()
    if len(means) > cfg.max_points:
        means = means[torch.randperm(len(means), generator=torch.Generator().manual_seed(0))[:cfg.max_points]]
    k = min(cfg.neighbours, len(means) - 1)
    LO, HI = robust_box(means, cfg.percentile)
    whole = float((HI - LO).norm())
    if k < 1 or whole == 0:
        return 1.0
    d = torch.from_numpy(cKDTree(means.numpy()).query(means.numpy(), k=k + 1, workers=-1)[0][:, -1])
    lo, hi = robust_box(means[d <= cfg.dense_factor * torch.quantile(d, 0.25)], cfg.percentile)
    return 1.2 * float((hi - lo).norm()) / whole


def content_box(gmap: GaussianMap, cfg: ContentConfig) -> tuple[Tensor, Tensor]:
    """The box of the map's smaller Gaussians (`cfg.size_quantile`), enlarged by `cfg.margin`.
    -> (lo [3], hi [3]) float64"""
    finite = gmap.finite_mask()
    size = gmap.log_scales[finite].amax(-1).float()
    sample = size if len(size) <= 1_000_000 else size[torch.randperm(len(size), generator=torch.Generator().manual_seed(0))[:1_000_000]]
    small = size <= torch.quantile(sample, cfg.size_quantile)  # torch.quantile takes at most 16M values
    lo, hi = robust_box(gmap.means[finite][small], cfg.percentile)
    pad = cfg.margin * (hi - lo)
    return lo - pad, hi + pad


def content_mask(gmap: GaussianMap, cfg: ContentConfig) -> tuple[Optional[Tensor], dict]:
    """[N] bool of the Gaussians inside the content box, or None when the map is registered whole (disabled, or
    the box is not much smaller than the map's); and what was decided, for transform.json."""
    if not cfg.enabled:
        return None, {"cropped": False, "why": "--content.no-enabled"}
    ratio = dense_extent_ratio(gmap, cfg)
    info = {"extent_ratio": round(ratio, 4), "max_extent_ratio": cfg.max_extent_ratio}
    if ratio >= cfg.max_extent_ratio:
        return None, dict(info, cropped=False)
    lo, hi = content_box(gmap, cfg)
    m = gmap.means.double().cpu()
    inside = ((m >= lo) & (m <= hi)).all(-1) & gmap.finite_mask().cpu()
    return inside.to(gmap.device), dict(info, cropped=True, kept=int(inside.sum()), of=len(gmap),
                                        box=[lo.tolist(), hi.tolist()])


def with_features_of(whole: GaussianMap, content: GaussianMap, mask: Tensor) -> GaussianMap:
    """`whole` with the features of its content subset `content` (= whole.select(mask), features lifted since);
    each Gaussian outside takes its nearest content Gaussian's feature, as lifting does for Gaussians no view saw."""
    from siren_ns.registration.lift import fill_from_nearest

    mask = mask.cpu()
    feats = torch.zeros((len(whole), content.features.shape[1]), dtype=content.features.dtype)
    feats[mask] = content.features.cpu()
    feats = fill_from_nearest(whole.means, feats, mask)
    return replace(whole, features=feats.to(whole.device), encoder=content.encoder, extra=content.extra)
