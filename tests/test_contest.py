import math

import torch

from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.contest import Candidate, ContestConfig, decide, same_pose

CFG = ContestConfig()
CENTRE = torch.zeros(3, dtype=torch.float64)


def _yaw(deg: float, shift: float = 0.0) -> Sim3:
    a = math.radians(deg)
    R = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    return Sim3(1.0, R, torch.tensor([shift, 0.0, 0.0], dtype=torch.float64))


def _decide(*specs, incumbent_trusted=True):
    """specs: (yaw degrees, agreement, thickness); the first is the incumbent."""
    cands = [Candidate(f"c{i}", "semantic", _yaw(d), a, 4000, th, incumbent=i == 0)
             for i, (d, a, th) in enumerate(specs)]
    same = [[same_pose(a.T_target_source, b.T_target_source, CENTRE, 1.0, 20.0, CFG) for b in cands] for a in cands]
    return decide(cands, same, incumbent_trusted, 0.05, 200, CFG)


def test_same_pose_needs_close_rotation_and_shift():
    assert same_pose(_yaw(0), _yaw(10, 0.05), CENTRE, 1.0, 20.0, CFG)
    assert not same_pose(_yaw(0), _yaw(30), CENTRE, 1.0, 20.0, CFG)
    assert not same_pose(_yaw(0), _yaw(0, 0.2), CENTRE, 1.0, 20.0, CFG)


def test_a_trusted_result_far_ahead_stands():
    v = _decide((0, 0.68, 0.1), (175, 0.52, 0.1), (3, 0.50, 0.1))  # the third is the first's pose
    assert v.winner == 0 and v.trusted and v.reason is None


def test_a_trusted_result_with_a_rival_as_good_is_refused():
    v = _decide((0, 0.70, 0.1), (180, 0.68, 0.1))
    assert v.winner == 0 and not v.trusted and "nearly as well" in v.reason


def test_a_clearly_better_distinct_candidate_takes_the_place_of_a_trusted_result():
    v = _decide((180, 0.65, 0.08), (0.5, 0.87, 0.09))
    assert v.winner == 1 and v.trusted and "87%" in v.reason


def test_a_better_candidate_below_the_bar_only_refuses():
    v = _decide((180, 0.55, 0.1), (110, 0.66, 0.1))
    assert v.winner == 0 and not v.trusted and "not clearly enough" in v.reason
    v = _decide((180, 0.67, 0.05), (0, 0.53, 0.1), incumbent_trusted=False)
    assert v.winner == 0 and not v.trusted and v.reason is None


def test_a_flat_or_unchecked_candidate_does_not_compete():
    v = _decide((0, 0.66, 0.1), (180, 0.88, 0.017), (90, math.nan, 0.0))
    assert v.winner == 0 and v.trusted and v.reason is None
    v = _decide((180, 0.65, 0.07), (178, 0.82, 0.017), (0.4, 0.81, 0.12), incumbent_trusted=False)
    assert v.winner == 2 and v.trusted


def test_describe_names_each_candidate_and_why_it_did_not_compete():
    from siren_ns.registration.contest import describe

    line = describe([
        {"label": "geometric", "depth_agreement": 0.874, "inlier_thickness": 0.09, "competes": True,
         "rotation_from_result_deg": 0.0, "same_pose_as": None},
        {"label": "semantic", "depth_agreement": 0.648, "inlier_thickness": 0.08, "competes": True,
         "rotation_from_result_deg": 179.8, "same_pose_as": None},
        {"label": "semantic runner-up", "depth_agreement": 0.82, "inlier_thickness": 0.017, "competes": False,
         "rotation_from_result_deg": 178.0, "same_pose_as": None},
        {"label": "union", "depth_agreement": math.nan, "inlier_thickness": math.nan, "competes": False,
         "rotation_from_result_deg": 0.3, "same_pose_as": "geometric"},
    ])
    assert "geometric 87%, the result" in line and "semantic 65%, 180° from the result" in line
    assert "82% (out:" in line and "not checked (one pose with geometric)" in line


def test_a_rival_standing_in_seen_empty_space_neither_wins_nor_casts_doubt():
    cands = [Candidate("semantic", "semantic", _yaw(0), 0.43, 4000, 0.1, incumbent=True, free_space=0.05),
             Candidate("geometric runner-up", "geometric", _yaw(71), 0.46, 4000, 0.1, free_space=0.30)]
    same = [[same_pose(a.T_target_source, b.T_target_source, CENTRE, 1.0, 20.0, CFG) for b in cands] for a in cands]
    assert not decide(cands, same, True, 0.05, 200, CFG).trusted  # without the free-space bar: refused
    v = decide(cands, same, True, 0.05, 200, CFG, max_free_space=0.11)
    assert v.winner == 0 and v.trusted and v.reason is None
    # nor can such a candidate win over a refusal, however well it draws
    cands[1].agreement = 0.95
    v = decide(cands, same, False, 0.05, 200, CFG, max_free_space=0.11)
    assert v.winner == 0 and not v.trusted


def test_a_winner_without_a_checkable_rival_must_keep_out_of_seen_empty_space():
    def unrivalled(free_space):
        cands = [Candidate("semantic", "semantic", _yaw(0), 0.72, 4000, 0.1, incumbent=True, free_space=free_space),
                 Candidate("semantic runner-up", "semantic", _yaw(160), 0.80, 4000, 0.02)]  # flat: no rival
        same = [[same_pose(a.T_target_source, b.T_target_source, CENTRE, 1.0, 20.0, CFG) for b in cands]
                for a in cands]
        return decide(cands, same, False, 0.05, 200, CFG, max_free_space=0.11)
    v = unrivalled(0.02)  # as the correct unrivalled winners measured (0.004-0.035)
    assert v.winner == 0 and v.trusted and "no distinct one checkable" in v.reason
    for fs in (0.097, math.nan):  # the disjoint pair's; not measured
        v = unrivalled(fs)
        assert v.winner == 0 and not v.trusted and v.reason is None
