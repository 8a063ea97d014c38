"""Our vectorised hash-grid encoding (siren_ns.method.hashgrid) against nerfstudio's torch
HashEncoding (the slow reference: it gathers the 8 corners one by one) and against a float64 loop
written straight from the Instant-NGP equations."""

from __future__ import annotations

import itertools

import pytest
import torch

from siren_ns.method.field import SemanticField
from siren_ns.method.hashgrid import HASH_PRIMES, HashGridEncoding, grid_resolutions

CONFIGS = [
    dict(num_levels=16, min_res=16, max_res=1024, log2_hashmap_size=19, features_per_level=2),
    dict(num_levels=8, min_res=16, max_res=2048, log2_hashmap_size=12, features_per_level=4),  # many collisions
    dict(num_levels=3, min_res=4, max_res=37, log2_hashmap_size=10, features_per_level=1),
]


def _pair(cfg, seed):
    from nerfstudio.field_components.encodings import HashEncoding

    ref = HashEncoding(**cfg, implementation="torch")
    ours = HashGridEncoding(**cfg)
    g = torch.Generator().manual_seed(seed)
    table = torch.randn(ref.hash_table.shape, generator=g)  # O(1) values: a real test of the weights
    with torch.no_grad():
        ref.hash_table.copy_(table)
        ours.hash_table.copy_(table)
    return ref, ours


@pytest.mark.parametrize("cfg", CONFIGS)
def test_resolutions_are_nerfstudios(cfg):
    from nerfstudio.field_components.encodings import HashEncoding

    ref = HashEncoding(**cfg, implementation="torch")
    assert torch.equal(grid_resolutions(cfg["num_levels"], cfg["min_res"], cfg["max_res"]), ref.scalings.float())


@pytest.mark.parametrize("seed,cfg", list(enumerate(CONFIGS)))
def test_same_outputs_and_gradients_as_nerfstudio_given_the_same_table(seed, cfg):
    ref, ours = _pair(cfg, seed)
    g = torch.Generator().manual_seed(100 + seed)
    x = torch.rand(3000, 3, generator=g)
    x[:5] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.25, 0.75], [1e-7, 1 - 1e-7, 0.3], [0.0, 1.0, 0.5]])
    x_ref, x_ours = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    out_ref, out_ours = ref(x_ref), ours(x_ours)
    assert out_ours.shape == out_ref.shape == (3000, cfg["num_levels"] * cfg["features_per_level"])
    torch.testing.assert_close(out_ours, out_ref, rtol=1e-5, atol=1e-6)
    up = torch.randn(out_ref.shape, generator=g)
    (out_ref * up).sum().backward()
    (out_ours * up).sum().backward()
    torch.testing.assert_close(ours.hash_table.grad, ref.hash_table.grad, rtol=1e-5, atol=1e-5)
    # Position gradients agree off the voxel faces (at an integer coordinate nerfstudio's ceil corner
    # coincides with the floor corner and its one-sided derivative is 0; ours takes the upper voxel's).
    s = x[:, None, :] * ours.resolutions[:, None]
    off_faces = (s != torch.floor(s)).all(-1).all(-1)
    off_faces[:5] = False
    assert off_faces.sum() > 2900
    torch.testing.assert_close(x_ours.grad[off_faces], x_ref.grad[off_faces], rtol=1e-4, atol=1e-3)


def _loop_reference(x, table, cfg):
    """Float64, one point, level and corner at a time, from the equations in siren_ns.method.hashgrid."""
    L, F, T = cfg["num_levels"], cfg["features_per_level"], 2 ** cfg["log2_hashmap_size"]
    b = (cfg["max_res"] / cfg["min_res"]) ** (1 / (L - 1))
    table = table.double()
    out = torch.zeros(len(x), L * F, dtype=torch.float64)
    for p, point in enumerate(x.double().tolist()):
        for level in range(L):
            n_l = int(cfg["min_res"] * b**level + 1e-9)
            s = [c * n_l for c in point]
            lo = [int(c // 1) for c in s]
            for corner in itertools.product((0, 1), repeat=3):
                c = [lo[i] + corner[i] for i in range(3)]
                h = (c[0] * HASH_PRIMES[0]) ^ (c[1] * HASH_PRIMES[1]) ^ (c[2] * HASH_PRIMES[2])
                w = 1.0
                for i in range(3):
                    f = s[i] - lo[i]
                    w *= f if corner[i] else 1 - f
                out[p, level * F:(level + 1) * F] += w * table[level * T + h % T]
    return out


@pytest.mark.parametrize("cfg", CONFIGS[1:])
def test_matches_a_float64_loop_over_the_equations(cfg):
    _, ours = _pair(cfg, 7)
    x = torch.rand(40, 3, generator=torch.Generator().manual_seed(8))
    with torch.no_grad():
        out = ours(x)
    torch.testing.assert_close(out.double(), _loop_reference(x, ours.hash_table.detach(), cfg), rtol=1e-5, atol=1e-5)


def test_state_dict_is_nerfstudios():
    ref, ours = _pair(CONFIGS[1], 3)
    assert list(ours.state_dict()) == list(ref.state_dict()) == ["hash_table"]
    fresh = HashGridEncoding(**CONFIGS[1])
    fresh.load_state_dict(ref.state_dict())
    assert torch.equal(fresh.hash_table, ref.hash_table)


def test_field_implementations_torch_and_nerfstudio_agree():
    aabb = torch.tensor([[-1.0, -2.0, -1.0], [1.0, 2.0, 3.0]])
    cfg = dict(num_levels=6, min_res=8, max_res=256, log2_hashmap_size=14, features_per_level=2, hidden_dim=32)
    ours = SemanticField(aabb, 16, implementation="torch", **cfg)
    ref = SemanticField(aabb, 16, implementation="nerfstudio", **cfg)
    ref.load_state_dict(ours.state_dict())
    x = torch.randn(500, 3, generator=torch.Generator().manual_seed(0)) * 3  # inside and outside the box
    torch.testing.assert_close(ours(x), ref(x), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="implementation"):
        SemanticField(aabb, 16, implementation="cuda-magic")
