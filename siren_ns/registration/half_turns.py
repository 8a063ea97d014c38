"""Half-turn candidates: the poses a symmetric scene confuses with the truth.

A room that looks like itself after a 180° turn about its vertical gives every route's correspondences the
turned pose (the hard suite's plain pairs, seeds 0 and 8: 4–12x the voxels the truth covers), and then no
correspondence supports the truth's translation. Its rotation is known, up to the symmetry: a symmetric point
set's symmetry axes are principal axes. With rotation and scale fixed, the translation that makes the two
maps' occupancy overlap best is found globally by one FFT cross-correlation, with no basin to start in.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from siren_ns.gaussians import robust_box
from siren_ns.geometry.axis_angle import axis_angle_to_rotmat
from siren_ns.geometry.sim3 import Sim3

MAX_CELLS = 128
"""Cells per axis of either occupancy grid at most (the voxel grows beyond that): the correlation grid is at
most 256³ floats."""


def grid_box(points: Tensor, margin: float = 0.05) -> tuple[Tensor, Tensor]:
    """points: [N, 3] -> (lo [3], hi [3]) float64: the 1–99 % `robust_box`, widened by `margin` of its size
    (floaters far outside would blow up the grid)."""
    lo, hi = robust_box(points, 1.0)
    pad = margin * (hi - lo)
    return lo - pad, hi + pad


def occupancy(points: Tensor, lo: Tensor, voxel: float, shape: list[int]) -> Tensor:
    """points: [N, 3] -> [X, Y, Z] float32: how many points fall in each cell of the grid whose corner is `lo`
    [3]; points outside it are dropped."""
    idx = ((points - lo) / voxel).floor().long()
    inside = ((idx >= 0) & (idx < torch.tensor(shape))).all(1)
    idx = idx[inside]
    grid = torch.zeros(shape, dtype=torch.float32)
    grid.view(-1).index_add_(0, (idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2],
                             torch.ones(len(idx)))
    return grid


def correlation_peaks(source_points: Tensor, target_points: Tensor, voxel: float, k: int,
                      separation: int = 3) -> list[tuple[float, Tensor]]:
    """The k translations t at which source_points + t overlap target_points best, best first: the highest local
    maxima (at least `separation` cells apart) of the cross-correlation of the two maps' occupancy, each cell
    weighted by the square root of its count (a dense floor would outweigh the objects on it).
    source_points: [N, 3], target_points: [M, 3] -> [(score, t [3] float64)], t accurate to a cell."""
    src, tgt = source_points.double(), target_points.double()
    (lo_s, hi_s), (lo_t, hi_t) = grid_box(src), grid_box(tgt)
    voxel = max(voxel, float(torch.maximum(hi_s - lo_s, hi_t - lo_t).max()) / MAX_CELLS)
    n_s = ((hi_s - lo_s) / voxel).ceil().long() + 1
    n_t = ((hi_t - lo_t) / voxel).ceil().long() + 1
    n = (n_s + n_t).tolist()  # long enough that no two shifts wrap onto one cell
    g_s = occupancy(src, lo_s, voxel, n).sqrt()
    g_t = occupancy(tgt, lo_t, voxel, n).sqrt()
    # c[d] = Σ_x g_t[x + d] g_s[x]: source cell x lands on target cell x + d.
    c = torch.fft.irfftn(torch.fft.rfftn(g_t) * torch.fft.rfftn(g_s).conj(), s=n)
    local_max = c[None, None]
    for axis in range(3):  # a box's maximum, one axis at a time: the same values for 3·(2s + 1) comparisons a cell
        kernel = [1, 1, 1]
        kernel[axis] = 2 * separation + 1
        local_max = F.max_pool3d(local_max, kernel, stride=1, padding=[k // 2 for k in kernel])
    local_max = local_max[0, 0]
    score = torch.where(c >= local_max, c, torch.zeros_like(c)).flatten()
    top = torch.topk(score, min(k, score.numel()))
    peaks = []
    for value, i in zip(top.values.tolist(), top.indices.tolist()):
        if value <= 0:
            break
        d = torch.tensor([i // (n[1] * n[2]), (i // n[2]) % n[1], i % n[2]])
        d = torch.where(d >= n_t, d - torch.tensor(n), d)  # shifts below zero wrapped to the end
        peaks.append((value, lo_t - lo_s + d.double() * voxel))
    return peaks


def half_turns(T: Sim3, axes: Tensor, source_points: Tensor, target_points: Tensor, voxel: float,
               peaks: int) -> list[tuple[str, Sim3]]:
    """T turned by 180° about each of the target's `axes` [3, 3] (columns), each turn placed at the `peaks` best
    translations of `correlation_peaks`. source_points: [N, 3], target_points: [M, 3] ->
    [(label, T_target_source)]"""
    out = []
    for a in range(axes.shape[1]):
        R = axis_angle_to_rotmat(axes[:, a].double() * math.pi) @ T.R.double()
        moved = T.s * source_points.double() @ R.T
        for rank, (_, t) in enumerate(correlation_peaks(moved, target_points, voxel, peaks)):
            out.append((f"turned 180° about principal axis {a + 1} (placement {rank + 1})", Sim3(T.s, R, t)))
    return out
