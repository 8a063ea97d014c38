"""The free-space check: a map turned onto the other puts Gaussians where the other saw empty space."""

import dataclasses

import pytest
import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.verify import VerifyConfig, free_space_violations
from siren_ns.render.view_planning import principal_frame


@pytest.fixture(scope="module")
def pair():
    cfg = SUITES["easy"](1)
    return make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=8_000)))


def _half_turn_about_vertical(target) -> Sim3:
    """180° about the target's least-spread axis (its floor's normal) through its centre."""
    centre, R, _, _ = principal_frame(target.means)
    up = R[:, 2]
    turn = 2 * torch.outer(up, up) - torch.eye(3, dtype=torch.float64)  # the rotation by π about `up`
    return Sim3.translation(centre) @ Sim3(1.0, turn, torch.zeros(3, dtype=torch.float64)) @ Sim3.translation(-centre)


def test_the_truth_keeps_to_free_space_and_a_half_turn_does_not(pair):
    ext = pair.target.robust_extent()
    cfg = VerifyConfig()
    truth = free_space_violations(pair.source, pair.target, pair.T_target_source, cfg, ext)
    turned = free_space_violations(pair.source, pair.target, _half_turn_about_vertical(pair.target) @
                                   pair.T_target_source, cfg, ext)
    assert truth < 0.3 * cfg.max_free_space < cfg.max_free_space < turned


def test_maps_that_never_meet_give_no_violation(pair):
    ext = pair.target.robust_extent()
    far = Sim3.translation(torch.tensor([10 * ext, 0.0, 0.0], dtype=torch.float64)) @ pair.T_target_source
    out = free_space_violations(pair.source, pair.target, far, VerifyConfig(), ext)
    assert not out > 0  # nan (nothing projects where the other draws) or 0
