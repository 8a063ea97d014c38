import math

import pytest
import torch

from siren_ns.geometry.axis_angle import axis_angle_to_rotmat
from siren_ns.geometry.metrics import rotation_error_deg
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.half_turns import correlation_peaks, grid_box, half_turns, occupancy
from siren_ns.render.view_planning import principal_frame


def _reference_correlation(source: torch.Tensor, target: torch.Tensor, voxel: float) -> dict[tuple, float]:
    """Σ over source cells x of √count_t(x + d) · √count_s(x), for every shift d that overlaps anything, cell by
    cell; cells counted from each set's robust box corner as `correlation_peaks` does."""
    cells = []
    for pts in (source, target):
        lo, hi = grid_box(pts)
        idx = ((pts - lo) / voxel).floor().long()
        inside = ((idx >= 0) & (idx <= ((hi - lo) / voxel).ceil().long())).all(1)
        counts: dict[tuple, int] = {}
        for c in map(tuple, idx[inside].tolist()):
            counts[c] = counts.get(c, 0) + 1
        cells.append((lo, counts))
    (lo_s, cs), (lo_t, ct) = cells
    scores: dict[tuple, float] = {}
    for xs, ns in cs.items():
        for xt, nt in ct.items():
            d = tuple(b - a for a, b in zip(xs, xt))
            scores[d] = scores.get(d, 0.0) + math.sqrt(ns * nt)
    return {d: v for d, v in scores.items()}, lo_s, lo_t


def test_occupancy_counts_points_per_cell_and_drops_the_outside():
    pts = torch.tensor([[0.05, 0.05, 0.05], [0.06, 0.01, 0.09], [0.15, 0.05, 0.05], [5.0, 0.0, 0.0]])
    grid = occupancy(pts, torch.zeros(3), 0.1, [2, 2, 2])
    assert grid[0, 0, 0] == 2 and grid[1, 0, 0] == 1 and grid.sum() == 3


def test_correlation_peaks_match_a_cell_by_cell_correlation():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(300, 3, generator=g, dtype=torch.float64) * torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)
    source = target[:150] - torch.tensor([0.7, -0.3, 0.2], dtype=torch.float64)
    voxel = 0.1
    ref, lo_s, lo_t = _reference_correlation(source, target, voxel)
    peaks = correlation_peaks(source, target, voxel, 3)
    assert len(peaks) == 3 and peaks[0][0] >= peaks[1][0] >= peaks[2][0]
    best = max(ref.values())
    for score, t in peaks:
        d = tuple(int(v) for v in torch.round((t - (lo_t - lo_s)) / voxel).tolist())
        assert abs(score - ref.get(d, 0.0)) < 1e-3 * best  # each peak is the correlation at its own shift
    assert abs(peaks[0][0] - best) < 1e-3 * best  # and the first is the highest
    # The shared half lands back on itself, to within a cell of the grids' corners.
    assert (peaks[0][1] - torch.tensor([0.7, -0.3, 0.2], dtype=torch.float64)).abs().max() < 2 * voxel


def _room(g: torch.Generator) -> torch.Tensor:
    """A floor with three boxes on it, none placed symmetrically. -> [N, 3]"""
    floor = torch.rand(3000, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 3.0, 0.02], dtype=torch.float64)
    boxes = []
    for corner, size in (((0.4, 0.3), (0.6, 0.4, 0.8)), ((2.6, 1.9), (0.9, 0.7, 0.5)), ((3.1, 0.4), (0.5, 0.5, 1.2))):
        u = torch.rand(150, 3, generator=g, dtype=torch.float64)
        boxes.append(torch.tensor([*corner, 0.0], dtype=torch.float64) + u * torch.tensor(size, dtype=torch.float64))
    return torch.cat([floor, *boxes]) - torch.tensor([2.0, 1.5, 0.0], dtype=torch.float64)


def test_a_half_turn_about_the_vertical_is_placed_back_on_the_truth():
    g = torch.Generator().manual_seed(1)
    target = _room(g)
    T_true = Sim3(1.7, axis_angle_to_rotmat(torch.tensor([0.3, -0.2, 1.1], dtype=torch.float64)),
                  torch.tensor([0.4, -0.8, 0.3], dtype=torch.float64))
    source = T_true.inverse().apply(_room(g))  # a second scan of the same room
    flip = axis_angle_to_rotmat(torch.tensor([0.0, 0.0, math.pi], dtype=torch.float64))
    T_turned = Sim3(1.0, flip, torch.tensor([0.5, 0.2, 0.0], dtype=torch.float64)) @ T_true
    _, axes, _, _ = principal_frame(target)
    placed = half_turns(T_turned, axes, source, target, 0.05, 2)
    assert len(placed) == 6 and "principal axis 3 (placement 1)" in placed[4][0]
    T = placed[4][1]
    # The turn is about the principal vertical, which the boxes tilt off the floor's normal: the placed rotation
    # is off by twice that (the polish takes it from there), the placement by about as much at the overlap.
    tilt = math.degrees(math.acos(min(abs(float(axes[2, 2])), 1.0)))
    assert 0 < tilt < 2
    assert rotation_error_deg(T.R, T_true.R) < 2 * tilt + 0.01
    assert abs(T.s - T_true.s) < 1e-9
    centre = source.mean(0, keepdim=True)
    assert (T.apply(centre) - T_true.apply(centre)).norm() < 3 * 0.05


def _contest_on_a_turned_result(placements: int, second_route: bool = False):
    """A generated pair whose only route result is the truth turned 180° about the target's vertical, backed by
    70 % of its correspondences and refused (no RANSAC runner-up): what the hard suite's plain pairs give.
    second_route: all of them back the turn, and a geometric route without a result holds pairs of the truth.
    -> (contest's result, whether the contest decided, T_true), in the centred maps' frames"""
    import dataclasses

    from siren_ns.bench.pairs import SUITES, make_registration_pair
    from siren_ns.registration import pipeline as P

    cfg = SUITES["easy"](0)
    pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=8000)))
    (source, c_s), (target, c_t) = pair.source.centred(), pair.target.centred()
    T_true = Sim3.translation(-c_t) @ pair.T_target_source @ Sim3.translation(c_s)
    centre, axes, _, _ = principal_frame(target.means)
    R_turn = axis_angle_to_rotmat(axes[:, 2].double() * math.pi)
    T_wrong = Sim3(1.0, R_turn, centre.double() - R_turn @ centre.double()) @ T_true
    g = torch.Generator().manual_seed(0)
    overlap = torch.nonzero(pair.source_in_overlap).squeeze(-1)
    p = source.means[overlap[torch.randperm(len(overlap), generator=g)[:2000]]].double()
    turned = torch.rand(len(p), generator=g) < (1.0 if second_route else 0.7)
    q = torch.where(turned[:, None], T_wrong.apply(p), T_true.apply(p))
    ones = torch.ones(len(p), dtype=torch.float64)
    sets = {"semantic": P._Correspondences(p, q, ones, {})}
    if second_route:
        sets["geometric"] = P._Correspondences(p, T_true.apply(p), ones, {})
    support = {"inlier_fraction": 0.7, "coverage_voxels": 300, "coverage_fraction": 0.3}
    results = {"semantic": P.RouteResult("semantic", T_wrong, False, "flat", {}, support)}
    ccfg = P.CoarseConfig(polish=dataclasses.replace(P.CoarseConfig().polish, enabled=False))
    ccfg.contest.half_turn_placements = placements
    won, by_contest = P._contest(results["semantic"], results, sets, source, target, torch.arange(len(source)),
                                 torch.arange(len(target)), ccfg, lambda s: None, {})
    return won, by_contest, T_true


@pytest.mark.parametrize("second_route", [False, True])
def test_a_refused_half_turn_is_turned_back_and_wins_the_contest(second_route):
    won, by_contest, T_true = _contest_on_a_turned_result(2, second_route)
    assert by_contest and won.trusted, won.reason
    assert "turned 180° about principal axis 3" in won.support["contest_winner"]
    # Unpolished: the principal vertical's tilt and one cell of the placement grid are all that is left.
    assert rotation_error_deg(won.T_target_source.R, T_true.R) < 2.0
    labels = [c["label"] for c in won.support["contest"]]
    assert labels[0] == "semantic" and all("turned" in label for label in labels[1:])
    winner = next(c for c in won.support["contest"] if c["label"] == won.support["contest_winner"])
    # No semantic pair backs the truth: its depths are seen from the correspondences that do.
    assert winner["viewed_from"] == ("geometric" if second_route else "semantic")


def test_without_half_turns_the_refused_turn_stays_refused():
    won, by_contest, T_true = _contest_on_a_turned_result(0)
    assert not by_contest and not won.trusted
    assert rotation_error_deg(won.T_target_source.R, T_true.R) > 170
