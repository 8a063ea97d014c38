"""Nearest neighbours of a fixed point set on any torch device: a k-d tree on the CPU; elsewhere a grid of
cells as large as the search radius, or chunked brute force where the radius is near the set's size (a GPU
compares 30k × 30k points faster than a tree is built and copied back)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


def brute_force_nearest(x: Tensor, points: Tensor, max_distance: float, chunk: int | None = None) -> tuple[Tensor, Tensor]:
    """The nearest of `points` [M, 3] to each of `x` [N, 3], as scipy's cKDTree.query(k=1,
    distance_upper_bound=max_distance) answers: (d [N] float64, j [N] int64), d = inf and j = M where none
    lies within max_distance. `chunk` rows of x at a time (None: as many as fit in free memory).

    The nearest is picked by a matrix product (|x|² + |p|² − 2 x·p, in float64 about the points' mean, so
    that far from the origin the digits are kept), and its distance is then that of the difference: exact; the
    choice differs from the tree's only between points equally near to within about 1e-14 of the map's extent
    squared. (cdist's difference-based kernel, used before, took 22 of the 24 s of the demo pair's semantic
    route on an H100, in the ICP polish, against 1 s for the whole route on that machine's CPU.)"""
    d_out = torch.full((len(x),), float("inf"), dtype=torch.float64, device=x.device)
    j_out = torch.full((len(x),), len(points), dtype=torch.int64, device=x.device)
    if len(points) == 0:
        return d_out, j_out
    centre = points.double().mean(0)
    p, q = points.double() - centre, x.double() - centre
    p2 = (p * p).sum(1)
    chunk = chunk or _rows_fitting(x.device, len(points))
    for a in range(0, len(x), chunk):
        qa = q[a:a + chunk]
        j = torch.addmm(p2[None], qa, p.T, alpha=-2).argmin(1)
        d_out[a:a + chunk], j_out[a:a + chunk] = (qa - p.index_select(0, j)).norm(dim=1), j
    far = ~(d_out < max_distance)
    d_out[far], j_out[far] = float("inf"), len(points)
    return d_out, j_out


@dataclass
class _Grid:
    """A point set sorted into cubic cells of side `cell` (`grid_nearest`)."""

    points: Tensor
    """[M, 3] float64."""
    cell: float
    lo: Tensor
    """[3] the set's lower corner."""
    top: Tensor
    """[3] the highest cell index per axis (float)."""
    stride: Tensor
    """[3] int64 key strides; a cell's key is ((index + 2) · stride).sum()."""
    order: Tensor
    """[M] the points sorted by key."""
    keys: Tensor
    """[K] the occupied cells' keys, ascending..."""
    counts: Tensor
    """...how many points each holds..."""
    starts: Tensor
    """...and where its run begins in `order`."""


def _grid(points: Tensor, cell: float) -> _Grid | None:
    """points [M, 3] in cells of side `cell` -> None where the cells would not fit int64 keys (or no grid
    applies: no points, a cell not finite and positive)."""
    if len(points) == 0 or not math.isfinite(cell) or cell <= 0:
        return None
    p = points.double()
    lo = p.min(0).values
    cells = ((p - lo) / cell).floor()
    top = cells.max(0).values
    dims = top + 5  # a query's cell is clamped to [-1, top + 1], then shifted by 2: its neighbours stay inside
    if float(dims.log2().sum()) > 62:
        return None
    stride = torch.stack([dims[1] * dims[2], dims[2], torch.ones_like(dims[2])]).long()
    key_p = ((cells.long() + 2) * stride).sum(1)
    order = key_p.argsort()
    keys, counts = torch.unique_consecutive(key_p[order], return_counts=True)
    return _Grid(p, cell, lo, top, stride, order, keys, counts, counts.cumsum(0) - counts)


def _grid_query(grid: _Grid, x: Tensor, max_pairs: int | None = None) -> tuple[Tensor, Tensor] | None:
    """`grid_nearest` of x [N, 3] within the grid's cell size, or None where brute force is cheaper."""
    p, q, n, m = grid.points, x.double(), len(x), len(grid.points)
    cell_q = torch.minimum(torch.maximum(((q - grid.lo) / grid.cell).floor(), torch.full_like(grid.top, -1)),
                           grid.top + 1)
    key_q = ((cell_q.long() + 2) * grid.stride).sum(1)
    around = torch.stack(torch.meshgrid(*[torch.arange(-1, 2, device=x.device)] * 3, indexing="ij"), -1)
    key_n = key_q[:, None] + (around.reshape(27, 3) * grid.stride).sum(1)  # [N, 27]
    pos = torch.searchsorted(grid.keys, key_n).clamp(max=len(grid.keys) - 1)
    count = torch.where(grid.keys[pos] == key_n, grid.counts[pos], 0)
    per_query = count.sum(1)
    if int(per_query.sum()) > n * m // 4:
        return None
    d_out = torch.full((n,), float("inf"), dtype=torch.float64, device=x.device)
    j_out = torch.full((n,), m, dtype=torch.int64, device=x.device)
    max_pairs = max_pairs or int(max(2 ** 16, min(2 ** 26, _free_bytes(x.device) // (4 * 100))))  # ~100 B a pair
    ends = per_query.cumsum(0).cpu()
    a = 0
    while a < n:  # query blocks of at most max_pairs candidates (or one query)
        b = max(int(torch.searchsorted(ends, int(ends[a - 1]) + max_pairs if a else max_pairs, right=True)), a + 1)
        cnt = count[a:b].reshape(-1)
        slot = torch.repeat_interleave(torch.arange(len(cnt), device=x.device), cnt)
        if len(slot):
            first = (cnt.cumsum(0) - cnt)[slot]
            j = grid.order[grid.starts[pos[a:b].reshape(-1)][slot] + torch.arange(len(slot), device=x.device) - first]
            i = a + slot // 27
            d = (q[i] - p[j]).norm(dim=1)
            d_out.scatter_reduce_(0, i, d, "amin")
            nearest = d == d_out[i]
            j_out.scatter_reduce_(0, i[nearest], j[nearest], "amin")
        a = b
    far = ~(d_out < grid.cell)
    d_out[far], j_out[far] = float("inf"), m
    return d_out, j_out


def grid_nearest(x: Tensor, points: Tensor, max_distance: float, max_pairs: int | None = None
                 ) -> tuple[Tensor, Tensor] | None:
    """`brute_force_nearest`'s answer from a grid of cells of side max_distance: a query's candidates are the
    points in the 27 cells around its own, which hold every point within max_distance, so the answer is exact
    (the same distances; ties may pick another index). Compares each query with its neighbourhood instead of
    the whole set. `max_pairs` candidate pairs at a time (None: from free memory). -> None where the
    neighbourhoods hold more than a quarter of all N × M pairs (a max_distance near the set's size: brute
    force is then cheaper) or the grid would not fit int64 keys."""
    grid = _grid(points, max_distance)
    return None if grid is None else _grid_query(grid, x, max_pairs)


def _free_bytes(device: torch.device) -> int:
    """Free memory of a CUDA device; 1 GiB elsewhere (the blocks' size on a CPU)."""
    return torch.cuda.mem_get_info(device)[0] if device.type == "cuda" else 2 ** 30


def _rows_fitting(device: torch.device, m: int) -> int:
    """Rows of a brute-force block whose [rows, m] distance matrices fit in a quarter of the free memory."""
    return int(max(64, min(65536, _free_bytes(device) // (4 * 8 * max(m, 1)))))


class NearestNeighbours:
    """Nearest point of a fixed set, for repeated queries, on the set's device."""

    def __init__(self, points: Tensor, workers: int | None = None):
        """points: [M, 3]; a k-d tree when they are on the CPU, queried by `workers` threads (None: as many as
        torch uses; the answers do not depend on it). The ICP polish queries 30k points 30 times per route:
        two threads halve that on 2 cores."""
        self.points = points
        self.workers = workers or torch.get_num_threads()
        self._tree = None
        self._grids: dict[float, _Grid | None] = {}  # the device path's grid per search radius
        if points.device.type == "cpu":
            from scipy.spatial import cKDTree

            self._tree = cKDTree(points.detach().double().numpy())

    def query(self, x: Tensor, max_distance: float) -> tuple[Tensor, Tensor]:
        """x: [N, 3] on the set's device -> (d [N] float64, j [N] int64) there: inf and M where no point lies
        within max_distance."""
        if self._tree is None:
            x = x.to(self.points)
            if max_distance not in self._grids:  # the polish's radius shrinks, then stays: a few distinct ones
                self._grids[max_distance] = _grid(self.points, max_distance)
            grid = self._grids[max_distance]
            found = None if grid is None else _grid_query(grid, x)
            return found if found is not None else brute_force_nearest(x, self.points, max_distance)
        d, j = self._tree.query(x.detach().double().numpy(), k=1, distance_upper_bound=max_distance,
                                workers=self.workers)
        return torch.from_numpy(d), torch.from_numpy(j).long()
