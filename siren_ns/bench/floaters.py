"""Floaters of a fused map: visible Gaussians away from everything its submaps drew with confidence."""

from __future__ import annotations

import itertools

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap

_NEIGHBOURS = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)))


def _cell_keys(cells: Tensor) -> Tensor:
    """[N, 3] int64 cells -> [N] int64 keys (21 bits an axis, offset so that negative cells fit)."""
    c = cells + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def supported_cells(points: Tensor, voxel: float) -> Tensor:
    """Sorted keys of the voxels holding `points` [P, 3] and of their 26 neighbours."""
    cells = torch.floor(points.double() / voxel).long()
    near = (cells[:, None, :] + _NEIGHBOURS.to(cells.device)).reshape(-1, 3)
    return torch.unique(_cell_keys(near))


def count_floaters(gmap: GaussianMap, supports: list[Tensor], voxel: float, min_opacity: float = 0.05) -> int:
    """Gaussians of `gmap` at least `min_opacity` opaque whose centre lies in none of the `supports` (each from
    `supported_cells` of one submap's confident Gaussians, in gmap's frame)."""
    visible = gmap.means[gmap.opacities >= min_opacity]
    keys = _cell_keys(torch.floor(visible.double() / voxel).long())
    inside = torch.zeros(len(keys), dtype=torch.bool)
    for s in supports:
        inside |= torch.isin(keys, s.to(keys.device)).cpu()
    return int((~inside).sum())
