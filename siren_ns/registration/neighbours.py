"""Nearest neighbours of a fixed point set on any torch device: a k-d tree on the CPU, chunked brute force
elsewhere (a GPU compares 30k × 30k points faster than a tree is built and copied back)."""

from __future__ import annotations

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


def _rows_fitting(device: torch.device, m: int) -> int:
    """Rows of a brute-force block whose [rows, m] distance matrices fit in a quarter of the free memory."""
    free = torch.cuda.mem_get_info(device)[0] if device.type == "cuda" else 2 ** 30
    return int(max(64, min(65536, free // (4 * 8 * max(m, 1)))))


class NearestNeighbours:
    """Nearest point of a fixed set, for repeated queries, on the set's device."""

    def __init__(self, points: Tensor, workers: int | None = None):
        """points: [M, 3]; a k-d tree when they are on the CPU, queried by `workers` threads (None: as many as
        torch uses; the answers do not depend on it). The ICP polish queries 30k points 30 times per route:
        two threads halve that on 2 cores."""
        self.points = points
        self.workers = workers or torch.get_num_threads()
        self._tree = None
        if points.device.type == "cpu":
            from scipy.spatial import cKDTree

            self._tree = cKDTree(points.detach().double().numpy())

    def query(self, x: Tensor, max_distance: float) -> tuple[Tensor, Tensor]:
        """x: [N, 3] on the set's device -> (d [N] float64, j [N] int64) there: inf and M where no point lies
        within max_distance."""
        if self._tree is None:
            return brute_force_nearest(x.to(self.points), self.points, max_distance)
        d, j = self._tree.query(x.detach().double().numpy(), k=1, distance_upper_bound=max_distance,
                                workers=self.workers)
        return torch.from_numpy(d), torch.from_numpy(j).long()
