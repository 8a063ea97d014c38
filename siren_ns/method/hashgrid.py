"""A multi-resolution hash-grid encoding (Instant-NGP, Müller et al. 2022, §3), vectorised over
levels and corners so that one training step costs a few dozen kernel launches and no host syncs.

For level l of L, the grid resolution is N_l = ⌊N_min · b^l⌋ with b = exp((ln N_max − ln N_min) / (L − 1)).
A point x ∈ [0, 1]³ is scaled to x·N_l; the 8 corners c of its voxel are hashed as
h(c) = (c_x·π_1 ⊕ c_y·π_2 ⊕ c_z·π_3) mod T with π = (1, 2654435761, 805459861), T the per-level
table size (a power of two), and the level's feature is the trilinear interpolation of the 8 looked-up
F-vectors. Every level is hashed (no dense indexing of coarse levels), as nerfstudio's torch grid does,
so that, given the same table, both compute the same function (checked in tests/test_hashgrid.py).

All levels share one table [L·T, F] (level l owns rows l·T … (l+1)·T − 1), the layout of nerfstudio's
`HashEncoding.hash_table`, so the parameter (and checkpoints) carry over between the two.
The lookup is one `index_select` over all P·L·8 corners; its backward is one `index_add_`
(atomic adds), not the sort that advanced indexing's backward (`index_put_` with accumulation) runs.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

HASH_PRIMES = (1, 2654435761, 805459861)
"""π_1, π_2, π_3 of the spatial hash."""


def grid_resolutions(num_levels: int, min_res: int, max_res: int) -> Tensor:
    """[L] float32 per-level resolutions ⌊N_min · b^l⌋.

    Computed in float64 with a relative nudge of 1e-9 before the floor, so that levels whose exact
    value is an integer (here 64, 256 and 1024 for 16 levels from 16 to 1024) are not rounded down.
    """
    if num_levels < 1:
        raise ValueError("num_levels must be >= 1")
    b = math.exp((math.log(max_res) - math.log(min_res)) / (num_levels - 1)) if num_levels > 1 else 1.0
    levels = torch.arange(num_levels, dtype=torch.float64)
    return torch.floor(min_res * b**levels * (1 + 1e-9)).float()


def hash_grid_encode(x: Tensor, table: Tensor, resolutions: Tensor, level_offsets: Tensor, primes: Tensor,
                     table_size: int) -> Tensor:
    """Hash-grid features of points.

    x: [P, 3] in [0, 1] (float32; differentiable: gradients reach x through the interpolation weights);
    table: [L·T, F]; resolutions: [L] float; level_offsets: [L] int64 (l·T); primes: [3] int64 (π);
    table_size: T, a power of two.
    -> [P, L·F], level-major (level l's F features at columns l·F … l·F + F − 1).
    """
    P, L, F = x.shape[0], resolutions.shape[0], table.shape[1]
    s = x[:, None, :] * resolutions[:, None]  # [P, L, 3] voxel coordinates
    floor = torch.floor(s)
    frac = s - floor  # [P, L, 3] position inside the voxel
    base = floor.long()
    # Per axis, (floor, floor + 1) times that axis's prime: [P, L, 3, 2].
    corner = torch.stack((base, base + 1), -1) * primes[:, None]
    h = corner[:, :, 0, :, None, None] ^ corner[:, :, 1, None, :, None] ^ corner[:, :, 2, None, None, :]  # [P, L, 2, 2, 2]
    rows = (h & (table_size - 1)) + level_offsets[:, None, None, None]  # mod T (T a power of two), then level l's block
    w_axis = torch.stack((1 - frac, frac), -1)  # [P, L, 3, 2] weights of the floor and ceiling corner
    w = w_axis[:, :, 0, :, None, None] * w_axis[:, :, 1, None, :, None] * w_axis[:, :, 2, None, None, :]
    vals = table.index_select(0, rows.reshape(-1)).view(P, L, 8, F)
    return (vals * w.reshape(P, L, 8, 1)).sum(2).reshape(P, L * F)


class HashGridEncoding(nn.Module):
    """Hash-grid encoding module with one parameter, `hash_table` [L·T, F] (nerfstudio's name and layout).

    The constants (resolutions, level offsets, primes) are non-persistent buffers: they follow the
    module to its device, so the forward pass copies nothing from the host.
    """

    def __init__(self, num_levels: int = 16, min_res: int = 16, max_res: int = 1024, log2_hashmap_size: int = 19,
                 features_per_level: int = 2, hash_init_scale: float = 0.001):
        super().__init__()
        self.num_levels = num_levels
        self.features_per_level = features_per_level
        self.table_size = 2**log2_hashmap_size
        # The initialisation nerfstudio's torch grid uses: uniform in ±hash_init_scale.
        self.hash_table = nn.Parameter(
            (torch.rand(self.table_size * num_levels, features_per_level) * 2 - 1) * hash_init_scale)
        self.register_buffer("resolutions", grid_resolutions(num_levels, min_res, max_res), persistent=False)
        self.register_buffer("level_offsets", torch.arange(num_levels, dtype=torch.long) * self.table_size,
                             persistent=False)
        self.register_buffer("primes", torch.tensor(HASH_PRIMES, dtype=torch.long), persistent=False)

    def get_out_dim(self) -> int:
        return self.num_levels * self.features_per_level

    def forward(self, x: Tensor) -> Tensor:
        """x: [P, 3] in [0, 1] -> [P, L·F]"""
        return hash_grid_encode(x, self.hash_table, self.resolutions, self.level_offsets, self.primes,
                                self.table_size)
