"""The semantic field ψ: R³ → R^D, a multi-resolution hash grid and a small MLP (SIREN.md §1)."""

from __future__ import annotations

import importlib.util

import torch
from torch import Tensor, nn


def contract_to_unit_cube(x: Tensor, aabb: Tensor) -> Tensor:
    """Map world points into [0, 1]³ for the hash grid: the scene box onto the middle half, the
    space outside it contracted (∞-norm, MERF-style) into the rest, so far points never wrap around.

    x: [..., 3]; aabb: [2, 3] (min, max) -> [..., 3] in [0, 1]
    """
    u = (x - aabb[0]) / (aabb[1] - aabb[0]) * 2 - 1  # box -> [-1, 1]
    n = u.abs().amax(-1, keepdim=True).clamp_min(1e-9)
    u = torch.where(n <= 1, u, (2 - 1 / n) * u / n)  # outside -> (1, 2)
    return (u + 2) / 4


def tcnn_usable() -> bool:
    return torch.cuda.is_available() and importlib.util.find_spec("tinycudann") is not None


IMPLEMENTATIONS = ("auto", "tcnn", "torch", "nerfstudio")
"""Semantic-field implementations: tinycudann's grid and MLP; our vectorised torch grid
(siren_ns.method.hashgrid) with a torch MLP; nerfstudio's torch grid (a slow reference: it
gathers the 8 corners one by one and copies its constants from the host on every call)."""


class SemanticField(nn.Module):
    """ψ(x): hash-grid encoding of the contracted position, then an MLP to D features.

    implementation: "auto" takes tinycudann when importable on CUDA and our vectorised torch grid
    otherwise; "nerfstudio" takes nerfstudio's torch grid. The torch grids share one state dict (the
    table `encoding.hash_table` [L·T, F] and the MLP's layers); tinycudann's differs, which is why
    every checkpoint also carries ψ(μ) baked per Gaussian.
    """

    def __init__(
        self,
        aabb: Tensor,
        out_dim: int,
        num_levels: int = 16,
        min_res: int = 16,
        max_res: int = 1024,
        log2_hashmap_size: int = 19,
        features_per_level: int = 2,
        hidden_dim: int = 128,
        num_layers: int = 2,
        implementation: str = "auto",
    ):
        super().__init__()
        from nerfstudio.field_components.encodings import HashEncoding
        from nerfstudio.field_components.mlp import MLP

        from siren_ns.method.hashgrid import HashGridEncoding

        if implementation not in IMPLEMENTATIONS:
            raise ValueError(f"unknown semantic-field implementation {implementation!r}: expected one of {IMPLEMENTATIONS}")
        impl = ("tcnn" if tcnn_usable() else "torch") if implementation == "auto" else implementation
        self.implementation = impl
        self.register_buffer("aabb", aabb.detach().clone().float())
        grid = dict(num_levels=num_levels, min_res=min_res, max_res=max_res, log2_hashmap_size=log2_hashmap_size,
                    features_per_level=features_per_level)
        if impl == "torch":
            self.encoding = HashGridEncoding(**grid)
        else:
            self.encoding = HashEncoding(**grid, implementation="torch" if impl == "nerfstudio" else impl)
        self.mlp = MLP(
            in_dim=num_levels * features_per_level, num_layers=num_layers, layer_width=hidden_dim, out_dim=out_dim,
            activation=nn.ReLU(), out_activation=None, implementation="tcnn" if impl == "tcnn" else "torch",
        )

    def forward(self, x: Tensor) -> Tensor:
        """x: [P, 3] world points -> [P, D] features (float32, not normalised)."""
        h = self.encoding(contract_to_unit_cube(x, self.aabb))
        return self.mlp(h).float()

    @torch.no_grad()
    def query_chunked(self, x: Tensor, chunk: int = 8192) -> Tensor:
        """ψ at many points without building a graph. x: [N, 3] -> [N, D]

        (The vectorised grid holds all P·L·8 corner indices, weights and features at once, several
        KiB per point at 16 levels: the chunk keeps that transient memory to tens of MiB.)"""
        return torch.cat([self(x[i : i + chunk]) for i in range(0, x.shape[0], chunk)]) if len(x) else \
            x.new_zeros((0, self.mlp.out_dim))
