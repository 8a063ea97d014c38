"""The free-space check: a map turned onto the other puts Gaussians where the other saw empty space."""

import dataclasses

import pytest
import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.verify import VerifyConfig, free_space_violations
from siren_ns.render.view_planning import plan_views, principal_frame
from siren_ns.render.visibility import depth_buffers, project_into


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


def _reference_violations(source, target, T, cfg: VerifyConfig, ext: float) -> float:
    """Each direction rendered afresh in the frame of the check: the moved source's views planned around the
    moved source itself."""
    opaque = lambda m: m.select(m.opacities >= cfg.min_opacity).without_features()  # noqa: E731
    tgt, moved = opaque(target), opaque(source.transformed(T))
    W = cfg.free_space_size
    H = round(0.75 * W)
    out = []
    for seer, other in ((tgt, moved), (moved, tgt)):
        cams = plan_views(seer, cfg.free_space_views, 0, W, H, oriented=True)
        buf = depth_buffers(seer, cams.c2w, cams.K, torch.tensor([[W, H]] * len(cams.c2w)), W, cfg.min_alpha)
        front = counted = 0
        for i, d in enumerate(buf.depth):
            for x in other.means.double():
                uv, z, inside = project_into(x[None], buf.c2w[i], buf.K[i], d.shape[1], d.shape[0])
                if inside[0] and torch.isfinite(d[int(uv[0, 1]), int(uv[0, 0])]):
                    counted += 1
                    front += bool(z[0] < d[int(uv[0, 1]), int(uv[0, 0])] - cfg.free_space_tolerance * ext)
        out.append(front / counted)
    return max(out)


def test_one_render_per_map_serves_every_transform_and_matches_rendering_each_afresh():
    cfg = SUITES["easy"](2)
    small = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=1_500)))
    ext = small.target.robust_extent()
    vcfg = VerifyConfig(free_space_views=4)
    seen: dict = {}
    for T in (small.T_target_source, _half_turn_about_vertical(small.target) @ small.T_target_source):
        cached = free_space_violations(small.source, small.target, T, vcfg, ext, seen=seen)
        buffers = seen["source"].buffers, seen["target"].buffers
        # each fraction counts thousands of centres: a pixel flipped by round-off moves it by a few of them
        assert abs(cached - _reference_violations(small.source, small.target, T, vcfg, ext)) < 0.01
    assert seen["source"].buffers is buffers[0] and seen["target"].buffers is buffers[1]
