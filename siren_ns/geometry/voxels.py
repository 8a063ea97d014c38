"""Points binned into cubic cells."""

from __future__ import annotations

import torch
from torch import Tensor


def voxel_ids(points: Tensor, voxel: float, corner: Tensor | None = None) -> Tensor:
    """[P] int64 id of each point's cubic cell of side `voxel`, cells counted from `corner` [3] (default: the points'
    own lower corner); ids 0..V-1 without gaps, in lexicographic order of the cells. points: [P, 3]."""
    corner = points.min(0).values if corner is None else corner
    cells = torch.floor((points - corner) / voxel).long()
    cells = cells - cells.min(0).values  # shifting by whole cells keeps the order; makes one int64 key possible
    span = cells.max(0).values + 1
    if float(span.double().prod()) < 2.0**62:  # one int64 key per cell: a 1-D unique, much cheaper than rows'
        key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
        return torch.unique(key, return_inverse=True)[1]
    return torch.unique(cells, dim=0, return_inverse=True)[1]
