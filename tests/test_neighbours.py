"""The device path of the neighbour search against scipy's k-d tree (the CPU path), and the registration stages
that use it run through it."""

import pytest
import torch

from siren_ns.registration.neighbours import NearestNeighbours, brute_force_nearest, grid_nearest


def _tree_answer(x, points, max_distance):
    from scipy.spatial import cKDTree

    d, j = cKDTree(points.numpy()).query(x.numpy(), k=1, distance_upper_bound=max_distance)
    return torch.from_numpy(d), torch.from_numpy(j).long()


@pytest.mark.parametrize("chunk", [7, None])
def test_brute_force_nearest_matches_the_kd_tree(chunk):
    g = torch.Generator().manual_seed(0)
    points = torch.rand(900, 3, generator=g, dtype=torch.float64) * 10 + 1e4  # far from the origin
    x = torch.cat([points[:50] + 1e-9, torch.rand(400, 3, generator=g, dtype=torch.float64) * 12 + 1e4 - 1])
    d, j = brute_force_nearest(x, points, 0.4, chunk)
    d_ref, j_ref = _tree_answer(x, points, 0.4)
    far = torch.isinf(d_ref)
    assert 0 < far.sum() < len(x)  # both kinds present
    assert torch.equal(torch.isinf(d), far) and (j[far] == len(points)).all()
    assert torch.allclose(d[~far], d_ref[~far], rtol=0, atol=1e-12)
    # a different index only where two points are equally near (ties)
    diff = (j != j_ref) & ~far
    assert torch.allclose((x[diff] - points[j[diff]]).norm(dim=-1), d_ref[diff], atol=1e-12)
    assert (j[:50] == torch.arange(50)).all()


@pytest.mark.parametrize("max_pairs", [50, None])
def test_grid_nearest_matches_the_kd_tree(max_pairs):
    g = torch.Generator().manual_seed(4)
    # a surface-like set far from the origin, with a dense clump and duplicated points (ties)
    sheet = torch.rand(3000, 3, generator=g, dtype=torch.float64) * torch.tensor([10.0, 10.0, 0.01]) + 1e4
    clump = 1e4 + 5 + 0.001 * torch.randn(500, 3, generator=g, dtype=torch.float64)
    points = torch.cat([sheet, clump, sheet[:20]])
    x = torch.cat([points[:50] + 1e-9, clump[:30],
                   torch.rand(600, 3, generator=g, dtype=torch.float64) * 14 + 1e4 - 2])  # many far away
    for radius in (0.05, 0.3):
        d, j = grid_nearest(x, points, radius, max_pairs)
        d_ref, j_ref = _tree_answer(x, points, radius)
        far = torch.isinf(d_ref)
        assert 0 < far.sum() < len(x)
        assert torch.equal(torch.isinf(d), far) and (j[far] == len(points)).all()
        assert torch.allclose(d[~far], d_ref[~far], rtol=0, atol=1e-12)
        diff = (j != j_ref) & ~far  # another index only between equally near points
        assert torch.allclose((x[diff] - points[j[diff]]).norm(dim=-1), d_ref[diff], atol=1e-12)


def test_grid_nearest_leaves_a_radius_near_the_set_size_to_brute_force():
    g = torch.Generator().manual_seed(5)
    points, x = torch.rand(300, 3, generator=g), torch.rand(40, 3, generator=g)
    assert grid_nearest(x, points, 2.0) is None
    assert grid_nearest(x, points, float("inf")) is None
    assert grid_nearest(x, points, 1e-30) is None  # more cells than int64 keys
    d_ref, j_ref = _tree_answer(x.double(), points.double(), 2.0)
    nn = NearestNeighbours(points.double())
    nn._tree = None  # the device path: brute force here
    d, j = nn.query(x.double(), 2.0)
    assert torch.allclose(d, d_ref, atol=1e-12) and torch.equal(j, j_ref)


def test_brute_force_nearest_of_an_empty_set_is_inf():
    d, j = brute_force_nearest(torch.zeros(3, 3), torch.zeros(0, 3), 1.0)
    assert torch.isinf(d).all() and (j == 0).all()


def test_nearest_neighbours_on_the_cpu_is_the_tree():
    g = torch.Generator().manual_seed(1)
    points, x = torch.rand(200, 3, generator=g, dtype=torch.float64), torch.rand(50, 3, generator=g, dtype=torch.float64)
    d_ref, j_ref = _tree_answer(x, points, 0.1)
    for workers in (1, 2, None):  # threads split the queries, not the answers
        nn = NearestNeighbours(points, workers)
        assert nn._tree is not None
        d, j = nn.query(x, 0.1)
        assert torch.equal(d, d_ref) and torch.equal(j, j_ref)


def test_the_polish_on_the_device_path_matches_the_tree(monkeypatch):
    """polish_icp with the device path's search (the grid, what runs on a GPU) lands where the k-d tree's does."""
    from siren_ns.geometry.sim3 import Sim3
    from siren_ns.registration import neighbours
    from siren_ns.registration.polish import PolishConfig, polish_icp

    g = torch.Generator().manual_seed(2)
    tgt = torch.rand(3000, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 3.0, 1.0], dtype=torch.float64)
    T_true = Sim3(1.7, torch.linalg.matrix_exp(torch.tensor([[0, -0.3, 0.1], [0.3, 0, -0.2], [-0.1, 0.2, 0]],
                                                             dtype=torch.float64)), torch.tensor([1.0, -2.0, 0.5]))
    src = T_true.inverse().apply(tgt[:2000]) + 0.002 * torch.randn(2000, 3, generator=g, dtype=torch.float64)
    start = Sim3(1.0, torch.eye(3, dtype=torch.float64), torch.tensor([0.03, 0.0, 0.0], dtype=torch.float64)) @ T_true
    by_tree = polish_icp(src, tgt, start, 5.0, PolishConfig())

    class Brute(NearestNeighbours):
        def __init__(self, points):
            super().__init__(points)
            self._tree = None

    monkeypatch.setattr(neighbours, "NearestNeighbours", Brute)
    monkeypatch.setattr("siren_ns.registration.polish.NearestNeighbours", Brute)
    by_brute = polish_icp(src, tgt, start, 5.0, PolishConfig())
    assert by_tree.accepted and by_brute.accepted
    assert (by_tree.T_target_source.matrix() - by_brute.T_target_source.matrix()).abs().max() < 1e-9
    assert (by_tree.T_target_source.matrix() - T_true.matrix()).abs().max() < 5e-3
