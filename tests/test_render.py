"""CPU rasterizer: against the per-pixel reference, finite differences, and densification info."""

from __future__ import annotations

import math

import pytest
import torch

from render_reference import reference_composite
from siren_ns.render import rasterize, render_map
from siren_ns.render.cameras import orbit_cameras
from siren_ns.render.cpu import composite
from siren_ns.render.rasterize import _project

from conftest import random_map


def _projected(gmap, cams, dtype=torch.float32):
    m = gmap
    radii, means2d, depths, conics, _ = _project(
        m.means.to(dtype), torch.nn.functional.normalize(m.quats.to(dtype), dim=-1), m.scales.to(dtype),
        cams.viewmats.to(dtype), cams.K.to(dtype), cams.width, cams.height, 0.3, 0.01, 1e10,
    )
    return radii[0], means2d[0].detach(), depths[0].detach(), conics[0].detach()


@pytest.mark.parametrize("seed,pair_budget", [(0, 2_000_000), (1, 2_000_000), (2, 2_000_000), (3, 300)])
def test_composite_matches_reference_values_and_gradients(seed, pair_budget, small_cameras):
    gmap = random_map(40, seed=seed, size=0.12)
    cams = small_cameras[seed % 3]
    radii, means2d, depths, conics = _projected(gmap, cams)
    assert (radii > 0).sum() > 10
    g = torch.Generator().manual_seed(seed)
    opac = torch.rand(40, generator=g) * 0.98 + 0.01
    vals = torch.rand(40, 5, generator=g)
    W, H = cams.width, cams.height

    leaves = [t.clone().requires_grad_() for t in (means2d, conics, opac, vals)]
    img, acc = composite(*leaves, depths, radii, W, H, pair_budget=pair_budget)
    ref_leaves = [t.clone().requires_grad_() for t in (means2d, conics, opac, vals)]
    ref_img, ref_acc = reference_composite(*ref_leaves, depths, radii, W, H)
    torch.testing.assert_close(img, ref_img, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(acc, ref_acc, atol=2e-5, rtol=1e-4)

    w_img = torch.randn(img.shape, generator=g)
    w_acc = torch.randn(acc.shape, generator=g)
    ((img * w_img).sum() + (acc * w_acc).sum()).backward()
    ((ref_img * w_img).sum() + (ref_acc * w_acc).sum()).backward()
    for ours, ref in zip(leaves, ref_leaves):
        scale = ref.grad.abs().max().clamp_min(1e-3)
        torch.testing.assert_close(ours.grad / scale, ref.grad / scale, atol=2e-4, rtol=1e-3)


def test_composite_without_autograd_gives_the_same_image(small_cameras):
    # Without autograd the compositor skips what only its backward reads; the image must not change.
    gmap = random_map(60, seed=4, size=0.12)
    cams = small_cameras[0]
    radii, means2d, depths, conics = _projected(gmap, cams)
    g = torch.Generator().manual_seed(4)
    opac, vals = torch.rand(60, generator=g) * 0.98 + 0.01, torch.rand(60, 4, generator=g)
    with_grad = composite(means2d.requires_grad_(), conics, opac, vals, depths, radii, cams.width, cams.height)
    with torch.no_grad():
        without = composite(means2d, conics, opac, vals, depths, radii, cams.width, cams.height)
    assert with_grad[0].requires_grad and not without[0].requires_grad
    for a, b in zip(with_grad, without):
        assert torch.equal(a.detach(), b)


def test_composite_handles_saturation_and_termination():
    # Many opaque Gaussians on one spot: alpha clamps at 0.999 and compositing must stop at T <= 1e-4.
    n = 12
    means2d = torch.full((n, 2), 8.0) + torch.randn(n, 2, generator=torch.Generator().manual_seed(0)) * 0.1
    conics = torch.tensor([[0.05, 0.0, 0.05]]).repeat(n, 1)
    opac = torch.full((n,), 0.995)
    vals = torch.rand(n, 3, generator=torch.Generator().manual_seed(1))
    depths = torch.arange(n, dtype=torch.float32).flip(0)
    radii = torch.full((n,), 12, dtype=torch.int32)
    img, acc = composite(means2d, conics, opac, vals, depths, radii, 16, 16, pair_budget=50)
    ref_img, ref_acc = reference_composite(means2d, conics, opac, vals, depths, radii, 16, 16)
    torch.testing.assert_close(img, ref_img, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(acc, ref_acc, atol=1e-5, rtol=1e-5)
    assert 0.999 < acc.max() < 1 - 1e-4  # opaque pixels exist, and stopped before T <= 1e-4


def test_composite_gradcheck_float64(small_cameras):
    gmap = random_map(12, seed=3, size=0.15)
    radii, means2d, depths, conics = _projected(gmap, small_cameras[0], torch.float64)
    opac = torch.linspace(0.3, 0.8, 12, dtype=torch.float64)
    vals = torch.rand(12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    W, H = small_cameras.width, small_cameras.height

    def f(m2d, con, op, v):
        img, acc = composite(m2d, con, op, v, depths, radii, W, H)
        return img, acc

    inputs = tuple(t.clone().requires_grad_() for t in (means2d, conics, opac, vals))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-3)


def test_rasterize_gradcheck_through_projection_and_sh():
    """Finite differences of the whole CPU path w.r.t. 3D parameters (float64)."""
    gmap = random_map(8, sh_degree=1, seed=5, size=0.2)
    cams = orbit_cameras(torch.zeros(3), 2.5, 1, width=20, height=16, fov_x_deg=50)
    d = torch.float64

    def f(means, quats, log_scales, logits, sh):
        out = rasterize(
            means, quats, log_scales.exp(), torch.sigmoid(logits), sh, cams.viewmats.to(d), cams.K.to(d),
            cams.width, cams.height, sh_degree=1,
        )
        return out.rgb, out.alpha, out.depth * out.alpha

    inputs = tuple(
        t.to(d).clone().requires_grad_()
        for t in (gmap.means, gmap.quats, gmap.log_scales, gmap.opacity_logits[:, 0], gmap.sh)
    )
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-3)


def test_rasterize_outputs_depth_alpha_features_background(small_cameras):
    gmap = random_map(200, n_features=6, seed=7)
    bg = torch.tensor([[0.2, 0.4, 0.6]]).repeat(len(small_cameras), 1)
    out = render_map(gmap, small_cameras, features=True, backgrounds=bg)
    C, H, W = len(small_cameras), small_cameras.height, small_cameras.width
    assert out.rgb.shape == (C, H, W, 3) and out.depth.shape == (C, H, W, 1)
    assert out.alpha.shape == (C, H, W, 1) and out.features.shape == (C, H, W, 6)
    empty = out.alpha[..., 0] < 1e-6
    assert empty.any()
    torch.testing.assert_close(out.rgb[empty], bg[:, None, None].expand(C, H, W, 3)[empty])
    # Expected depth lies within the depth range of the visible Gaussians.
    z = out.info["depths"][out.info["radii"] > 0]
    hit = out.alpha[..., 0] > 0.5
    assert (out.depth[..., 0][hit] >= z.min() - 1e-4).all() and (out.depth[..., 0][hit] <= z.max() + 1e-4).all()


def test_depth_only_render_gives_the_full_renders_depth_and_alpha(small_cameras):
    gmap = random_map(400, sh_degree=3, seed=5)
    full = render_map(gmap, small_cameras)
    depth = render_map(gmap, small_cameras, depth_only=True)
    assert depth.rgb is None and depth.features is None
    torch.testing.assert_close(depth.alpha, full.alpha, rtol=0, atol=1e-6)
    hit = full.alpha > 1e-3
    torch.testing.assert_close(depth.depth[hit], full.depth[hit], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="depth-only"):
        render_map(random_map(10, n_features=2, seed=1), small_cameras, features=True, depth_only=True)


def test_empty_and_culled_scene(small_cameras):
    gmap = random_map(5, seed=1)
    gmap.means += torch.tensor([0.0, 0.0, 100.0])  # far outside every view
    params = [t.clone().requires_grad_() for t in (gmap.means, gmap.quats, gmap.scales)]
    out = rasterize(params[0], params[1], params[2], gmap.opacities, gmap.sh, small_cameras.viewmats, small_cameras.K,
                    small_cameras.width, small_cameras.height, sh_degree=3)
    assert out.alpha.abs().sum() == 0
    out.rgb.sum().backward()
    assert all(p.grad is None or torch.all(p.grad == 0) for p in params)


def test_info_means2d_grad_and_absgrad(small_cameras):
    gmap = random_map(30, sh_degree=0, seed=11, size=0.12)
    cams = small_cameras[:1]
    means = gmap.means.clone().requires_grad_()
    out = rasterize(means, gmap.quats, gmap.scales, gmap.opacities, gmap.sh, cams.viewmats, cams.K, cams.width,
                    cams.height, sh_degree=0, absgrad=True)
    info = out.info
    info["means2d"].retain_grad()
    w = torch.randn(out.rgb.shape, generator=torch.Generator().manual_seed(0))
    (out.rgb * w).sum().backward()
    m2d = info["means2d"]
    assert m2d.grad.shape == (1, 30, 2) and info["radii"].shape == (1, 30) and info["radii"].dtype == torch.int32
    assert info["width"] == cams.width and info["height"] == cams.height and info["n_cameras"] == 1

    # Reference absgrad: Σ over pixels of |∂L_pixel/∂means2d|, via a per-pixel copy of means2d.
    radii, means2d, depths, conics = info["radii"][0], m2d[0].detach(), info["depths"][0].detach(), info["conics"][0].detach()
    from gsplat.cuda._torch_impl import _spherical_harmonics

    campos = cams.c2w[0, :3, 3]
    colors = torch.clamp_min(_spherical_harmonics(0, gmap.means - campos, gmap.sh) + 0.5, 0)
    HW = cams.width * cams.height
    per_pix = means2d[None].repeat(HW, 1, 1).requires_grad_()
    vals = torch.cat((colors, depths[:, None]), -1)
    img, _ = reference_composite(means2d, conics, gmap.opacities, vals, depths, radii, cams.width, cams.height,
                                 per_pixel_means2d=per_pix)
    (img[..., :3] * w[0]).sum().backward()
    ref_abs = per_pix.grad.abs().sum(0)
    ref_grad = per_pix.grad.sum(0)
    torch.testing.assert_close(m2d.grad[0], ref_grad, atol=1e-4, rtol=1e-3)
    torch.testing.assert_close(m2d.absgrad[0], ref_abs, atol=1e-4, rtol=1e-3)
    assert (m2d.absgrad[0] >= m2d.grad[0].abs() - 1e-6).all()


def test_default_strategy_densifies_on_cpu(small_cameras):
    """gsplat's DefaultStrategy (what splatfacto uses) runs from our info on CPU and grows the map."""
    from gsplat.strategy import DefaultStrategy

    gmap = random_map(300, sh_degree=1, seed=2, size=0.05)
    params = torch.nn.ParameterDict({
        "means": gmap.means, "scales": gmap.log_scales, "quats": gmap.quats,
        "opacities": gmap.opacity_logits[:, 0], "sh0": gmap.sh_dc[:, None], "shN": gmap.sh_rest,
    })
    optimizers = {k: torch.optim.Adam([p], lr=1e-3) for k, p in params.items()}
    strategy = DefaultStrategy(refine_start_iter=2, refine_every=3, reset_every=1000, grow_grad2d=1e-7, verbose=False)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state()
    target = torch.rand(len(small_cameras), small_cameras.height, small_cameras.width, 3, generator=torch.Generator().manual_seed(0))
    n0 = len(params["means"])
    for step in range(5):
        out = rasterize(
            params["means"], params["quats"], params["scales"].exp(), torch.sigmoid(params["opacities"]),
            torch.cat((params["sh0"], params["shN"]), 1), small_cameras.viewmats, small_cameras.K,
            small_cameras.width, small_cameras.height, sh_degree=1,
        )
        strategy.step_pre_backward(params, optimizers, state, step, out.info)
        (out.rgb - target).abs().mean().backward()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad()
        strategy.step_post_backward(params, optimizers, state, step, out.info, packed=False)
    assert len(params["means"]) > n0


def test_transformed_map_renders_identically_from_transformed_cameras():
    """The SH rotation end to end: a map moved by a Sim(3), seen from the moved cameras, looks the same."""
    from siren_ns.geometry import Sim3

    gmap = random_map(400, sh_degree=3, seed=4, size=0.05)
    gmap.sh_rest *= 3  # strong view dependence
    cams = orbit_cameras(torch.zeros(3), 2.5, 2, width=48, height=40, fov_x_deg=60)
    T = Sim3.random(torch.Generator().manual_seed(9), max_translation=50.0)
    moved = gmap.transformed(T)
    cams_moved = type(cams)(T.apply_to_poses(cams.c2w.double()).float(), cams.K, cams.width, cams.height)
    a = render_map(gmap, cams).rgb
    b = render_map(moved, cams_moved).rgb
    # float32 round-off (which differs between CPUs) can flip a pair across the 1/255 alpha cut-off or the
    # transmittance stop: bound how many pixels that may change, not how much one of them changes.
    diff = (a - b).abs().amax(-1)
    assert diff.mean() < 1e-4 and (diff > 1e-3).float().mean() < 0.005
    # Without rotating the SH bands, the images differ: the test can fail.
    wrong = type(moved)(**{**moved.__dict__, "sh_rest": gmap.sh_rest})
    assert (render_map(wrong, cams_moved).rgb - a).abs().mean() > 1e-2
