"""The fine photometric stage: its kernels against slow references, and the stage on perturbed map pairs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.geometry.axis_angle import axis_angle_to_rotmat
from siren_ns.geometry.metrics import rotation_error_deg, scale_error_pct, translation_error_pct
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration import fine as F
from siren_ns.registration.local_features import LocalFeatureConfig, extract, flow_matches, match_keypoints
from siren_ns.render.cameras import PinholeCameras, intrinsics, look_at
from siren_ns.render.visibility import seen_fraction


def _skew(w):
    return torch.tensor([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=torch.float64)


@pytest.mark.parametrize("w", [[0.0, 0.0, 0.0], [1e-7, -2e-7, 3e-7], [0.3, -0.2, 0.5], [2.0, 1.0, -0.5]])
def test_rotation_is_the_matrix_exponential(w):
    w = torch.tensor(w, dtype=torch.float64)
    torch.testing.assert_close(axis_angle_to_rotmat(w), torch.linalg.matrix_exp(_skew(w)), atol=1e-12, rtol=0)


def _cameras(n=4, width=64, height=48):
    eye = torch.tensor([[3.0 * math.cos(a), 3.0 * math.sin(a), 1.0] for a in torch.linspace(0, 2, n)], dtype=torch.float64)
    c2w = look_at(eye, torch.zeros_like(eye), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    return PinholeCameras(c2w.float(), intrinsics(60.0, width, height).expand(n, 3, 3).clone(), width, height)


def test_lift_keypoints_inverts_the_projection_and_rejects_edges():
    cams = _cameras(1)
    K, c2w = cams.K[0].double(), cams.c2w[0].double()
    depth = torch.full((48, 64), 2.5)
    depth[:, 40:] = 4.0  # a depth step at x = 40
    alpha = torch.ones(48, 64)
    alpha[:10] = 0.2  # faint at the top
    xy = np.array([[10.3, 20.7], [39.6, 25.5], [50.2, 30.1], [20.5, 5.5]], np.float32)
    pts, ok = F.lift_keypoints(xy, depth, alpha, c2w, K, 0.5, 0.05)
    assert ok.tolist() == [True, False, True, False]  # the second sits on the step, the fourth is faint
    for (x, y), p, z in zip(xy[ok.numpy()], pts[ok], (2.5, 4.0)):  # reference: project back, one point at a time
        cam = torch.linalg.inv(c2w) @ torch.cat((p, torch.ones(1, dtype=torch.float64)))
        assert abs(cam[2].item() - z) < 1e-9
        uv = K @ (cam[:3] / cam[2])
        assert abs(uv[0].item() - x) < 1e-4 and abs(uv[1].item() - y) < 1e-4


def test_reprojection_refinement_recovers_a_known_residual_despite_outliers():
    g = torch.Generator().manual_seed(0)
    cams = _cameras(4, 640, 480)  # 0.1 px of noise is then about 0.01° a match
    X = (torch.rand(400, 3, generator=g, dtype=torch.float64) - 0.5) * 1.5  # target points
    c = X.mean(0)
    R = axis_angle_to_rotmat(torch.tensor([0.01, -0.02, 0.015], dtype=torch.float64))
    D_true = Sim3(1.02, R, c + torch.tensor([0.01, -0.02, 0.005], dtype=torch.float64) - 1.02 * R @ c)
    P = D_true.inverse().apply(X)  # the moved source's points
    view = torch.arange(400) % 4
    w2c = torch.linalg.inv(cams.c2w.double())[view]
    K = cams.K.double()[view]

    def project(Y):  # reference: camera frame, then the pinhole
        cam = torch.einsum("mij,mj->mi", w2c[:, :3, :3], Y) + w2c[:, :3, 3]
        return torch.einsum("mij,mj->mi", K, cam / cam[:, 2:3])[:, :2]

    xy_t = project(X) + 0.1 * torch.randn(400, 2, generator=g, dtype=torch.float64)
    xy_s = project(P) + 0.1 * torch.randn(400, 2, generator=g, dtype=torch.float64)
    bad = torch.arange(400) < 60  # 15 % outliers, pixels far off
    xy_s[bad] += 8 * torch.randn(60, 2, generator=g, dtype=torch.float64)
    D, err = F.refine_reprojection(P, X, xy_s, xy_t, view, cams, threshold=2.0)
    assert rotation_error_deg(D.R, D_true.R) < 0.02 and abs(D.s / D_true.s - 1) < 1e-3
    assert (D.apply(P[~bad]) - X[~bad]).norm(dim=-1).max() < 5e-3
    assert (err[~bad] < 2.0).float().mean() > 0.98 and (err[bad] > 2.0).float().mean() > 0.8


def test_reprojection_jacobian_in_closed_form_equals_forward_mode_autodiff():
    g = torch.Generator().manual_seed(3)
    cams = _cameras(3, 320, 240)
    M = 50
    p = (torch.rand(M, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2
    q = p + 0.02 * torch.randn(M, 3, generator=g, dtype=torch.float64)
    view = torch.arange(M) % 3
    proj = (cams.K.double() @ torch.linalg.inv(cams.c2w.double())[:, :3])[view]
    xy_t, xy_s = (torch.rand(M, 2, generator=g, dtype=torch.float64) * 200 for _ in range(2))
    c = q.mean(0)
    D = F._Similarity(axis_angle_to_rotmat(torch.tensor([0.05, -0.03, 0.02], dtype=torch.float64)),
                      torch.tensor([0.01, 0.02, -0.03], dtype=torch.float64), 1.07)
    r, J = F.reprojection_residuals(D, c, p, q, proj, xy_t, xy_s, jacobian=True)

    def updated(delta):  # the reference: residuals of the composed update, differentiated by torch.func
        E = axis_angle_to_rotmat(delta[:3])
        moved = F._Similarity(E @ D.R, torch.exp(delta[6]) * (E @ D.t) + delta[3:6], torch.exp(delta[6]) * D.s)
        return F.reprojection_residuals(moved, c, p, q, proj, xy_t, xy_s)[0].reshape(-1)

    reference = torch.func.jacfwd(updated)(torch.zeros(7, dtype=torch.float64))
    assert torch.allclose(updated(torch.zeros(7, dtype=torch.float64)), r.reshape(-1))
    assert torch.allclose(J, reference, rtol=1e-9, atol=1e-9 * float(reference.abs().max()))


def test_flow_matches_recover_a_subpixel_shift():
    g = torch.Generator().manual_seed(1)
    base = torch.nn.functional.interpolate(torch.rand(1, 3, 24, 32, generator=g), (96, 128), mode="bicubic",
                                           align_corners=False).clamp(0, 1)[0]
    shift = (2.4, -1.3)
    grid_y, grid_x = torch.meshgrid(torch.arange(96.0), torch.arange(128.0), indexing="ij")
    grid = torch.stack(((grid_x - shift[0]) / 127 * 2 - 1, (grid_y - shift[1]) / 95 * 2 - 1), -1)
    moved = torch.nn.functional.grid_sample(base[None], grid[None], mode="bicubic", align_corners=True)[0]
    a, b = base.permute(1, 2, 0), moved.permute(1, 2, 0).clamp(0, 1)
    mask = torch.zeros(96, 128, dtype=torch.bool)
    mask[12:-12, 12:-12] = True
    xy_a, xy_b = flow_matches(a, b, mask, LocalFeatureConfig())
    assert len(xy_a) > 0.5 * int(mask[2::4, 2::4].sum())
    d = xy_b - xy_a
    assert np.abs(np.median(d, 0) - np.array(shift)).max() < 0.15
    assert (np.linalg.norm(d - np.array(shift), axis=1) < 0.5).mean() > 0.9


@pytest.mark.parametrize("method", ["sift", "xfeat"])
def test_keypoint_matches_recover_an_integer_shift_in_pixel_centre_coordinates(method):
    """A texture and the same texture cropped 16 px right and 8 px down: every match's displacement is that
    offset (XFeat's keypoints are whole pixels of its 8x8-cell heatmap, so the offset is a multiple of 8 and
    the size of 32, where the network sees the image as it is)."""
    g = torch.Generator().manual_seed(3)
    tex = torch.nn.functional.interpolate(torch.rand(1, 3, 50, 60, generator=g), (300, 360), mode="bicubic",
                                          align_corners=False).clamp(0, 1)[0].permute(1, 2, 0)
    H, W, off = 256, 320, np.array([16.0, 8.0])
    a, b = tex[20:20 + H, 20:20 + W], tex[28:28 + H, 36:36 + W]
    cfg = LocalFeatureConfig(method=method)
    ka, kb = extract(a, cfg), extract(b, cfg)
    assert ka[0].shape[1] == 2 and ka[1].shape[0] == len(ka[0])
    assert np.allclose(np.linalg.norm(ka[1], axis=1), 1, atol=1e-4)
    m = match_keypoints(ka, kb, (W, H), cfg)
    assert len(m) > 100
    err = np.linalg.norm(ka[0][m[:, 0]] - kb[0][m[:, 1]] - off, axis=1)
    assert (err < 1.0).mean() > 0.9, np.median(err)
    # pixel-centre convention: keypoints lie within the image, half a pixel in from the corner
    assert ka[0].min() >= 0.5 - 1e-4 and (ka[0] <= np.array([W, H]) - 0.5 + 1e-4).all()


@pytest.fixture(scope="module")
def self_pair():
    """One generated map and itself moved by a known Sim(3): at the truth both render identically."""
    cfg = SUITES["easy"](0)
    pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=6000)))
    target = pair.target.without_features()
    T_true = Sim3(1.7, axis_angle_to_rotmat(torch.tensor([0.2, -0.4, 1.0], dtype=torch.float64)),
                  torch.tensor([3.0, -1.0, 2.0], dtype=torch.float64))
    return target.transformed(T_true.inverse()), target, T_true


def _perturbed(source, target, T_true, deg, shift):
    ext = target.robust_extent()
    c = target.means.double().mean(0)
    R = axis_angle_to_rotmat(torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64), dim=0)
                    * math.radians(deg))
    return Sim3(1.01, R, c - 1.01 * R @ c + shift * ext * torch.tensor([0.6, 0.0, -0.8], dtype=torch.float64)) @ T_true


def _errors(T, T_true, source, target):
    return (rotation_error_deg(T.R, T_true.R), translation_error_pct(T, T_true, source.means.double(),
                                                                      target.robust_extent()), scale_error_pct(T, T_true))


@pytest.mark.parametrize("solver,features", [("depth", "flow"), ("photometric", "flow"), ("depth", "xfeat")])
def test_fine_stage_brings_a_perturbed_transform_back(self_pair, solver, features):
    source, target, T_true = self_pair
    start = _perturbed(source, target, T_true, 3.0, 0.02)
    cfg = F.FineConfig(views=8, width=160, height=120, solver=solver, rounds=4,
                       features=LocalFeatureConfig(method=features))
    res = F.refine(source, target, start, cfg)
    re, te, se = _errors(res.T_target_source, T_true, source, target)
    assert res.refined and res.confirmed and res.render_agreement > 0.5
    assert re < 0.1 and te < 0.1 and se < 0.1, (re, te, se, res.reason)
    assert res.cost_after < res.cost_before
    assert len(res.rounds) >= 2 and res.rounds[0]["update_deg"] > 1.0


def test_a_round_that_raises_the_geometric_cost_is_refused_without_rendering_it(self_pair, monkeypatch):
    source, target, T_true = self_pair
    start = _perturbed(source, target, T_true, 3.0, 0.02)
    cfg = F.FineConfig(views=6, width=96, height=72, rounds=3)
    renders = []
    render_map = F.render_map
    monkeypatch.setattr(F, "render_map", lambda *a, **k: renders.append(1) or render_map(*a, **k))
    # A tolerance of -1: any geometric cost counts as raised, so no round can be kept.
    res = F.refine(source, target, start, dataclasses.replace(cfg, geometric_tolerance=-1.0))
    assert not res.refined and res.T_target_source is start
    assert len(renders) == 2  # the target and the source at the start; not the refused estimate
    assert "raised the alignment cost" in res.reason and "cost" not in res.rounds[-1]
    assert res.rounds[0]["update_deg"] > 1.0  # round 1 found the residual: only the never-worse rule refused it


@pytest.mark.parametrize("gain,geometric_step,refined", [(0.005, 0.001, False), (0.0, 0.001, True),
                                                         (0.005, -0.01, True)])
def test_a_refinement_with_a_small_photometric_gain_must_lower_the_geometric_cost(self_pair, monkeypatch, gain,
                                                                                geometric_step, refined):
    from siren_ns.registration import polish

    source, target, T_true = self_pair
    start = _perturbed(source, target, T_true, 3.0, 0.02)
    photometric, geometric = [], []

    def flat_cost(a, b):  # each later estimate 0.1 % cheaper than the one before
        photometric.append(1)
        return 0.1 * (1 - 0.001 * (len(photometric) - 1)), 1000

    def geometric_cost(*args):  # rising within the tolerance (0.2 %), or falling
        geometric.append(1)
        return 1.0 + geometric_step * (len(geometric) - 1)

    monkeypatch.setattr(F, "photometric_cost", flat_cost)
    monkeypatch.setattr(polish, "alignment_cost", geometric_cost)
    cfg = F.FineConfig(views=6, width=96, height=72, rounds=2, min_photometric_gain=gain)
    res = F.refine(source, target, start, cfg)
    assert res.refined is refined and (res.T_target_source is start) is not refined


@pytest.mark.parametrize("floor,refined", [(0.99, True), (0.9995, False), (1.05, False)])
def test_a_round_that_raises_the_geometric_cost_is_judged_at_the_floor_icp_reaches_from_it(self_pair, monkeypatch,
                                                                                         floor, refined):
    """Hard-plain seed 1: the renders took the coarse 1.01° towards the truth, but that raised the geometric cost;
    ICP from there lands 0.6 % lower than the coarse result, and the refinement must count. A floor within the
    tolerance (0.2 %) of the coarse cost is no evidence of a deeper basin (hard seeds 1 and 3: 0.02 %)."""
    from siren_ns.registration import polish

    source, target, T_true = self_pair
    start = _perturbed(source, target, T_true, 3.0, 0.02)
    polished = []

    def polish_to_truth(src, tgt, T, ext, cfg, **_):
        polished.append(T)
        return polish.PolishResult(T_true, True, 1.1, floor)

    def geometric_cost(nn, points, T, distance):  # the coarse result 1.0; the truth `floor`; elsewhere raised
        if T is start:
            return 1.0
        return floor if torch.allclose(T.matrix(), T_true.matrix()) else 1.1

    monkeypatch.setattr(F, "polish_icp", polish_to_truth)
    monkeypatch.setattr(polish, "alignment_cost", geometric_cost)
    renders = []
    render_map = F.render_map
    monkeypatch.setattr(F, "render_map", lambda *a, **k: renders.append(1) or render_map(*a, **k))
    res = F.refine(source, target, start, F.FineConfig(views=6, width=96, height=72, rounds=2))
    assert polished and rotation_error_deg(polished[0].R, T_true.R) < 1.0  # round 1's own estimate, near the truth
    assert res.refined is refined
    if refined:
        assert res.rounds[1].get("polished_before_judging") and res.T_target_source.matrix().allclose(T_true.matrix())
    else:
        assert res.T_target_source is start and len(renders) == 2 and "cost" not in res.rounds[-1]
        assert res.rounds[-1]["geometric_cost_after_polish"] == floor


def test_fine_stage_keeps_a_transform_it_cannot_confirm(self_pair):
    source, target, T_true = self_pair
    wrong = _perturbed(source, target, T_true, 90.0, 0.0)
    res = F.refine(source, target, wrong, F.FineConfig(views=6, width=96, height=72))
    assert not res.refined and not res.confirmed
    assert res.T_target_source is wrong and "confirm" in res.reason


def test_fine_stage_without_overlap_says_so(self_pair):
    source, target, T_true = self_pair
    far = Sim3(T_true.s, T_true.R, T_true.t + 100 * target.robust_extent())
    res = F.refine(source, target, far, F.FineConfig(views=4, width=64, height=48))
    assert not res.refined and not res.confirmed and "no overlap" in res.reason


def test_register_pair_with_the_fine_stage_rechecks_trust_on_the_result():
    from siren_ns.registration.pipeline import CoarseConfig, register_pair

    cfg = SUITES["easy"](1)
    pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=6000)))
    res = register_pair(pair.source, pair.target, CoarseConfig(route="semantic"),
                        fine=F.FineConfig(views=6, width=128, height=96))
    assert res.trusted and res.fine["confirmed"] and "T_target_source_coarse" in res.fine
    re, te, _ = _errors(res.T_target_source, pair.T_target_source, pair.source, pair.target)
    assert re < 0.5 and te < 0.5
    assert res.seconds["fine"] > 0


def test_seen_fraction_matches_a_per_point_projection():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(200, 3, generator=g, dtype=torch.float64) * 2
    eye = torch.tensor([[0.0, 0, 6], [6, 0, 0], [0, 0, -6]], dtype=torch.float64)
    c2w = look_at(eye, torch.zeros_like(eye), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    c2w[2] = look_at(eye[2:], 2 * eye[2:], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))[0]  # looks away
    K = intrinsics(50.0, 64, 48, dtype=torch.float64).expand(3, 3, 3)
    size = torch.tensor([[64, 48]] * 3, dtype=torch.float64)
    got = seen_fraction(pts, c2w, K, size)
    for c in range(3):
        seen = 0
        for p in pts:
            x = torch.linalg.inv(c2w[c]) @ torch.cat((p, torch.ones(1, dtype=torch.float64)))
            u, v = float(K[c, 0, 0] * x[0] / x[2] + K[c, 0, 2]), float(K[c, 1, 1] * x[1] / x[2] + K[c, 1, 2])
            seen += bool(x[2] > 0 and 0 <= u < 64 and 0 <= v < 48)
        assert float(got[c]) == pytest.approx(seen / len(pts))
    assert float(got[2]) == 0.0 and float(got[0]) > 0.5


def test_fine_stage_renders_at_the_training_cameras_that_see_the_overlap(self_pair):
    """Both maps' training cameras (the source's in its own frame): the poses are those of them that see the
    overlap, the source's moved by the estimate; the stage still brings a perturbed transform back."""
    from siren_ns.io.training_cameras import TrainingCameras

    source, target, T_true = self_pair
    lo, hi = target.robust_box()
    centre, radius = ((lo + hi) / 2).double(), float((hi - lo).norm())
    az = torch.linspace(0, math.pi, 7, dtype=torch.float64)  # one side only
    eye = centre + radius * torch.stack((torch.cos(az), torch.sin(az), torch.full_like(az, 0.5)), -1)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    c2w = torch.cat((look_at(eye, centre.expand_as(eye), up), look_at(eye[:2], 2 * eye[:2] - centre, up)))  # 2 away
    K = intrinsics(60.0, 200, 150, dtype=torch.float64).expand(len(c2w), 3, 3).clone()
    size = torch.tensor([[200, 150]] * len(c2w), dtype=torch.float64)
    tgt_cams = TrainingCameras(c2w[:5], K[:5], size[:5])
    src_cams = TrainingCameras(c2w[5:], K[5:], size[5:]).moved(T_true.inverse())  # the source's own frame
    start = _perturbed(source, target, T_true, 2.0, 0.01)
    cfg = F.FineConfig(views=6, width=160, height=120, rounds=3)
    res = F.refine(source, target, start, cfg, training=(src_cams, tgt_cams))
    assert res.views["from"] == "training cameras"
    assert res.views["training_cameras"] == 9 and res.views["seeing_overlap"] == 7 and res.views["planned"] == 6
    re, te, se = _errors(res.T_target_source, T_true, source, target)
    assert res.refined and res.confirmed and re < 0.1 and te < 0.1, (re, te, se, res.reason)
    few = F.refine(source, target, start, dataclasses.replace(cfg, rounds=0), training=(None, TrainingCameras(
        c2w[7:], K[7:], size[7:])))
    assert few.views["from"] == "planned"  # the two cameras that look away see none of it
    refused = F.refine(source, target, start, dataclasses.replace(cfg, rounds=0, views_from="cameras"))
    assert not refused.refined and "training cameras see the overlap" in refused.reason
