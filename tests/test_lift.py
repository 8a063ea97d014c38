"""Feature lifting by blending weights: the fast path (one backward pass of a feature render) against a slow,
obvious per-pixel reference, and the contract of `lift_features`."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from conftest import random_map
from render_reference import reference_composite
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration import lift as lift_module
from siren_ns.registration.lift import (LiftConfig, captured_direction, features_from_sums, lift_features, lift_views,
                                        pooled_features, weighted_feature_sums)
from siren_ns.io.training_cameras import TrainingCameras
from siren_ns.render.cameras import look_at, orbit_cameras
from siren_ns.render.rasterize import _project, _sh_colors
from siren_ns.render.view_planning import content_length, image_size_for_length, principal_frame, spread_cameras
from siren_ns.semantics import upsample


def reference_weights(gmap, viewmat, K, width, height):
    """[H*W, N] compositing weight w_ip of every Gaussian i at every pixel p, by the per-pixel reference
    (each Gaussian composited as a one-hot channel of its own), and the reference RGB [H, W, 3]."""
    d = torch.float64
    quats = torch.nn.functional.normalize(gmap.quats.to(d), dim=-1)
    radii, means2d, depths, conics, _ = _project(gmap.means.to(d), quats, gmap.scales.to(d), viewmat[None].to(d),
                                                 K[None].to(d), width, height, 0.3, 0.01, 1e10)
    colors = _sh_colors(gmap.means.to(d), gmap.sh.to(d), gmap.sh_degree, viewmat[None].to(d))[0]
    N = len(gmap)
    values = torch.cat((torch.eye(N, dtype=d), colors), -1)
    img, _ = reference_composite(means2d[0], conics[0], gmap.opacities.to(d), values, depths[0], radii[0], width, height)
    return img[..., :N].reshape(height * width, N), img[..., N:]


def reference_sums(gmap, viewmat, K, width, height, features_of):
    """Σ_p w_ip F(p) and Σ_p w_ip, one pixel and one Gaussian at a time."""
    w, rgb = reference_weights(gmap, viewmat, K, width, height)
    F = features_of(rgb.float().clamp(0, 1)).double().reshape(height * width, -1)
    sums = torch.zeros(len(gmap), F.shape[1], dtype=torch.float64)
    weights = torch.zeros(len(gmap), dtype=torch.float64)
    for p in range(height * width):
        for i in range(len(gmap)):
            if w[p, i] > 0:
                sums[i] += w[p, i] * F[p]
                weights[i] += w[p, i]
    return rgb, sums, weights


class StubEncoder:
    """A deterministic 'encoder' of the rendered image: 4x4 average pools of (r, g, b, 1 − mean), unit length."""

    name = "stub"
    dim = 4

    def encode(self, images):
        x = images.permute(0, 3, 1, 2)
        x = torch.cat((x, 1 - x.mean(1, keepdim=True)), 1)
        x = torch.nn.functional.avg_pool2d(x, 4)
        return torch.nn.functional.normalize(x, dim=1).permute(0, 2, 3, 1)


def _features_of(rgb):
    H, W = rgb.shape[:2]
    return upsample(StubEncoder().encode(rgb[None])[0], H, W)


@pytest.mark.parametrize("seed", [0, 1])
def test_weighted_feature_sums_match_per_pixel_reference(seed):
    gmap = random_map(30, sh_degree=1, seed=seed, size=0.15)
    cams = orbit_cameras(torch.zeros(3), 2.5, 2, width=20, height=16, fov_x_deg=50)
    cam = cams[seed]
    vm, K = cam.viewmats[0], cam.K[0]
    rgb, sums, weights = weighted_feature_sums(gmap.means, gmap.quats, gmap.scales, gmap.opacities, gmap.sh, vm, K,
                                               cam.width, cam.height, _features_of, 4, sh_degree=gmap.sh_degree)
    ref_rgb, ref_sums, ref_weights = reference_sums(gmap, vm, K, cam.width, cam.height, _features_of)
    assert (ref_weights > 0).sum() >= 10  # the view sees a good part of the map
    torch.testing.assert_close(rgb.double(), ref_rgb.clamp(0, 1), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(weights.double(), ref_weights, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(sums.double(), ref_sums, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("weights_resolution", [1.0, 0.5])
def test_lift_features_is_the_weighted_average_over_views(monkeypatch, weights_resolution):
    """End to end against the reference: planned views, the encoder on each render, Σ w F / Σ w, unit length,
    unseen Gaussians (here: transparent ones) filled from their nearest seen neighbour. At weights_resolution
    0.5 the weights come from a half-size render, F area-averaged to it."""
    monkeypatch.setattr(lift_module, "get_encoder", lambda name: StubEncoder())
    gmap = random_map(25, sh_degree=0, seed=3, size=0.2)
    gmap.opacity_logits[:3] = -12.0  # below 1/255: never rendered, so never seen
    cfg = LiftConfig(encoder="stub", outside_views=2, inside_views=0, width=24, height=16, rotations=1,
                     weights_resolution=weights_resolution)
    calls = []
    lifted = lift_features(gmap, cfg, progress=lambda i, n: calls.append((i, n)))
    assert calls == [(1, 2), (2, 2)]

    sums = torch.zeros(len(gmap), 4, dtype=torch.float64)
    weights = torch.zeros(len(gmap), dtype=torch.float64)
    cams, _ = lift_views(gmap, cfg)
    W, H = cams.width, cams.height
    for i in range(len(cams)):
        vm, K = cams.viewmats[i], cams.K[i]
        if weights_resolution == 1.0:
            _, s, w = reference_sums(gmap, vm, K, W, H, _features_of)
        else:
            _, rgb = reference_weights(gmap, vm, K, W, H)
            F = _features_of(rgb.float().clamp(0, 1))
            F = torch.nn.functional.avg_pool2d(F.permute(2, 0, 1)[None], 2)[0].permute(1, 2, 0)  # 2x2 pixel means
            F = torch.nn.functional.normalize(F, dim=-1)
            K = K.clone()
            K[:2] *= 0.5
            _, s, w = reference_sums(gmap, vm, K, W // 2, H // 2, lambda _: F)
        sums, weights = sums + s, weights + w
    seen = weights >= cfg.min_weight
    assert not seen[:3].any() and seen[3:].sum() >= 15
    ref = torch.nn.functional.normalize(sums / weights.clamp_min(1e-12)[:, None], dim=-1)
    d = torch.cdist(gmap.means[:3].double(), gmap.means.double())
    d[:, ~seen] = math.inf
    ref[:3] = ref[d.argmin(1)]

    assert lifted.features.dtype == torch.float16 and lifted.encoder == "stub"
    torch.testing.assert_close(lifted.features.double(), ref, atol=2e-3, rtol=0)
    info = lifted.extra["lifted"]
    assert info["views"] == 2 and info["seen_fraction"] == pytest.approx(float(seen.double().mean()))
    assert torch.equal(lifted.means, gmap.means) and lifted.features.shape == (25, 4)


def test_features_from_sums_fill_and_refuse():
    means = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [1.1, 0, 0]])
    sums = torch.tensor([[2.0, 0], [0.0, 3.0], [0.0, 0.0]])
    feats, seen = features_from_sums(means, sums, torch.tensor([2.0, 3.0, 0.0]), 1e-3)
    assert seen.tolist() == [True, True, False]
    torch.testing.assert_close(feats, torch.tensor([[1.0, 0], [0, 1], [0, 1]]))
    with pytest.raises(ValueError, match="no Gaussian"):
        features_from_sums(means, sums, torch.zeros(3), 1e-3)


def test_time_budget_stops_after_the_first_view_that_sees_something(monkeypatch):
    monkeypatch.setattr(lift_module, "get_encoder", lambda name: StubEncoder())
    gmap = random_map(40, sh_degree=0, seed=5, size=0.1)
    out = lift_features(gmap, LiftConfig(encoder="stub", outside_views=4, inside_views=1, width=32, height=32,
                                         time_budget=0.0))
    assert out.extra["lifted"]["views"] == 1 and out.extra["lifted"]["planned_views"] == 5


def test_content_planning_sees_content_at_one_pixel_scale_whatever_the_extent_or_frame():
    """Box planning sees a cropped map's content larger in pixels; content planning does not, nor does
    a change of frame (scale 3) change either."""
    from siren_ns.bench.pairs import easy_suite, make_registration_pair

    pair = make_registration_pair(dataclasses.replace(easy_suite(0), scene=dataclasses.replace(
        easy_suite(0).scene, n_gaussians=4000)))
    full = pair.target
    lo, hi = full.robust_box()
    half = full.select((full.means - (lo + hi) / 2).norm(dim=-1) < 0.25 * (hi - lo).norm())
    moved = full.transformed(Sim3(3.0, torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)))

    def px_per_length(gmap, planning):
        cfg = LiftConfig(planning=planning, outside_views=1, inside_views=0, max_side=4096)
        cam = lift_views(gmap, cfg)[0][0]
        _, _, blo, bhi = principal_frame(gmap.means)
        depth = 0.7 * (bhi - blo).norm().item()
        return float(cam.K[0, 0, 0]) * content_length(gmap) / depth

    box = [px_per_length(m, "box") for m in (full, half, moved)]
    content = [px_per_length(m, "content") for m in (full, half, moved)]
    assert box[1] / box[0] > 1.5 and box[2] == pytest.approx(box[0], rel=1e-3)
    assert content == pytest.approx([LiftConfig().length_px] * 3, rel=1e-3)
    w, h, f = image_size_for_length(full, content_length(full), 1.5)
    assert w % 32 == 0 and h % 32 == 0 and f > 0


def _cameras(c2w: torch.Tensor, width: int = 480, height: int = 270) -> TrainingCameras:
    K = torch.tensor([[400.0, 0, width / 2], [0, 400.0, height / 2], [0, 0, 1]], dtype=torch.float64)
    return TrainingCameras(c2w.double(), K.expand(len(c2w), 3, 3).clone(),
                           torch.tensor([[width, height]] * len(c2w), dtype=torch.float64))


def test_a_map_with_training_cameras_is_lifted_from_spread_training_poses():
    """"auto" views of a map that brings cameras are a spread subset of them at the lifting budget of pixels, each
    with its own field of view; with fewer than 4 cameras, or "plan", the planned views."""
    wall = random_map(500, seed=1)
    centres = torch.stack(torch.meshgrid(torch.linspace(-1, 1, 6, dtype=torch.float64),
                                         torch.linspace(-1, 1, 5, dtype=torch.float64), indexing="ij"), -1).reshape(-1, 2)
    eye = torch.cat((centres, torch.full((30, 1), 3.0, dtype=torch.float64)), -1)
    c2w = look_at(eye, eye * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64),
                  torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    training = _cameras(c2w)
    cfg = LiftConfig(outside_views=8, inside_views=2)
    cams, how = lift_views(wall, cfg, training)
    assert how == "training cameras" and len(cams) == 10
    assert cams.width * cams.height == pytest.approx(cfg.width * cfg.height, rel=0.02)
    assert cams.width / cams.height == pytest.approx(480 / 270, rel=0.02)
    assert cams.K[:, 0, 0] / cams.width == pytest.approx(400 / 480, rel=1e-4)  # the field of view kept
    picked = {tuple(c.tolist()) for c in cams.c2w[:, :3, 3].double().round(decimals=4)}
    assert picked <= {tuple(c.tolist()) for c in eye.round(decimals=4)} and len(picked) == 10
    # spread: the picked centres reach across the grid, both ends of both axes
    xy = cams.c2w[:, :2, 3]
    assert float(xy[:, 0].max() - xy[:, 0].min()) > 1.5 and float(xy[:, 1].max() - xy[:, 1].min()) > 1.5
    planned, how = lift_views(wall, cfg, _cameras(c2w[:3]))
    assert how.startswith("planned")
    assert lift_views(wall, dataclasses.replace(cfg, views_from="plan"), training)[1].startswith("planned")
    with pytest.raises(ValueError, match="has none"):
        lift_views(wall, dataclasses.replace(cfg, views_from="cameras"))


def test_spread_cameras_orders_any_prefix_evenly():
    """Farthest-point order: a prefix never repeats a camera, and the second pick is the farthest from the first."""
    eye = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [5.0, 0, 0], [2.5, 0, 0]], dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
    c2w[:, :3, 3] = eye
    order = spread_cameras(c2w, 4).tolist()
    assert sorted(order) == [0, 1, 2, 3] and order[0] == 3  # nearest the mean centre (1.9) first
    assert order[1] in (0, 2) and spread_cameras(c2w, 2).tolist() == order[:2]


def test_planned_views_of_a_map_captured_from_one_side_all_look_that_way():
    """"plan" views of a wall-like map whose cameras looked one way: every view looks that way (at least as many
    as the outside views asked for), or the usual plan when none does; cameras that look both ways give no
    direction."""
    g = torch.Generator().manual_seed(0)
    n = 3000
    means = torch.cat((torch.rand(n, 2, generator=g) * 4 - 2, torch.randn(n, 1, generator=g) * 0.02), 1)
    wall = random_map(n, seed=1)
    wall = dataclasses.replace(wall, means=means.float())
    cfg = LiftConfig(outside_views=8, inside_views=2, views_from="plan")
    plain, how = lift_views(wall, cfg)
    assert how == "planned"
    into_wall = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)  # cameras on +z looking down at the wall
    assert (plain.c2w[:, :3, 2].double() @ into_wall <= cfg.facing_min_cos).sum() >= 3  # some look from behind
    down = torch.eye(4, dtype=torch.float64).repeat(6, 1, 1)
    down[:, :3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    facing, how = lift_views(wall, cfg, _cameras(down))
    assert how == "planned on the captured side"
    assert cfg.outside_views <= len(facing.c2w) <= len(plain.c2w)
    assert (facing.c2w[:, :3, 2].double() @ into_wall > cfg.facing_min_cos).all()
    assert (facing.c2w[:, :3, 3].double() @ into_wall < 0).all()  # every camera on the captured side

    sideways = torch.eye(4, dtype=torch.float64).repeat(6, 1, 1)
    sideways[:, :3, :3] = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=torch.float64)  # looking along +x
    no_view, how = lift_views(wall, dataclasses.replace(cfg, facing_min_cos=0.999), _cameras(sideways))
    assert how == "planned"
    torch.testing.assert_close(no_view.c2w, plain.c2w)  # none faces it closely enough: the usual plan

    c2w = torch.eye(4, dtype=torch.float64).repeat(6, 1, 1)
    c2w[:3, :3, 2] = into_wall
    c2w[3:, :3, 2] = -into_wall
    assert captured_direction(c2w) is None  # as many cameras look each way
    c2w[3:, :3, 2] = into_wall
    torch.testing.assert_close(captured_direction(c2w), into_wall)


def test_rotation_pooling_makes_xfeat_features_turn_with_the_image():
    from siren_ns.semantics import get_encoder

    enc = get_encoder("xfeat")
    g = torch.Generator().manual_seed(0)
    img = torch.nn.functional.interpolate(torch.rand(1, 3, 8, 8, generator=g), (32, 32), mode="bilinear")[0].permute(1, 2, 0)
    turned = torch.rot90(img, 1, dims=(0, 1))
    plain = pooled_features(enc, img)
    assert (plain * torch.rot90(pooled_features(enc, turned), -1, dims=(0, 1))).sum(-1).mean() < 0.95
    pooled = pooled_features(enc, img, image_scales=(2.0,), rotations=4)
    assert pooled.shape == (32, 32, 64)
    torch.testing.assert_close(torch.rot90(pooled, 1, dims=(0, 1)),
                               pooled_features(enc, turned, image_scales=(2.0,), rotations=4), atol=1e-4, rtol=0)


def test_oriented_frames_of_two_maps_of_one_place_agree_on_up():
    """The eigen-solver's signs flip the third axis between the two maps of easy pair 1 (their views would be
    upside down relative to each other); the skew-oriented frames agree."""
    from siren_ns.bench.pairs import easy_suite, make_registration_pair

    cfg = easy_suite(1)
    pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=4000)))
    R = pair.T_target_source.R.double()
    up = {}
    for oriented in (False, True):
        _, Rs, _, _ = principal_frame(pair.source.means, oriented)
        _, Rt, _, _ = principal_frame(pair.target.means, oriented)
        assert torch.allclose(torch.linalg.det(Rs), torch.tensor(1.0, dtype=torch.float64))
        up[oriented] = float((R @ Rs[:, 2]) @ Rt[:, 2])
    assert up[False] < -0.9 and up[True] > 0.9


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU and gsplat's kernels")
def test_gsplat_sums_match_cpu_sums():
    gmap = random_map(300, sh_degree=1, seed=2, size=0.08)
    cam = orbit_cameras(torch.zeros(3), 2.5, 1, width=64, height=48, fov_x_deg=50)
    out = {}
    for dev in ("cpu", "cuda"):
        m = gmap.to(dev)
        out[dev] = weighted_feature_sums(m.means, m.quats, m.scales, m.opacities, m.sh, cam.viewmats[0].to(dev),
                                         cam.K[0].to(dev), 64, 48, _features_of, 4, sh_degree=1)
    for a, b in zip(out["cpu"], out["cuda"]):
        torch.testing.assert_close(b.cpu(), a, atol=2e-3, rtol=2e-3)


def test_lifting_at_training_cameras_follows_a_map_far_from_its_origin(monkeypatch):
    """The map is lifted centred; its cameras move with it: the same features as the map near the origin."""
    monkeypatch.setattr(lift_module, "get_encoder", lambda name: StubEncoder())
    near = random_map(40, sh_degree=0, seed=5, size=0.2)
    eye = torch.tensor([[2.5, 0, 0.5], [0, 2.5, 0.5], [-2.5, 0, 0.5], [0, -2.5, 0.5]], dtype=torch.float64)
    c2w = look_at(eye, torch.zeros_like(eye), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    cfg = LiftConfig(encoder="stub", outside_views=4, inside_views=0, width=24, height=16, rotations=1)
    offset = Sim3(1.0, torch.eye(3, dtype=torch.float64), torch.tensor([300.0, -200.0, 50.0], dtype=torch.float64))
    far = near.transformed(offset)
    a = lift_features(near, cfg, training=_cameras(c2w, 24, 16))
    b = lift_features(far, cfg, training=_cameras(c2w, 24, 16).moved(offset))
    assert a.extra["lifted"]["views_from"] == "training cameras" and a.extra["lifted"]["seen_fraction"] > 0.5
    torch.testing.assert_close(b.features.float(), a.features.float(), atol=2e-3, rtol=0)
