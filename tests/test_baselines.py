"""Open3D baselines: frame conversion, recovery of a known transform, failure capture, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("open3d")

from siren_ns.bench import baselines as bl  # noqa: E402
from siren_ns.bench.baselines import (  # noqa: E402
    ALL_METHODS,
    CLASSICAL_PIPELINE,
    ICP_POINT_TO_PLANE,
    RANSAC_FPFH,
    BaselineConfig,
    normalising_transform,
    robust_box,
    run_open3d_baselines,
    to_original_frames,
)
from siren_ns.bench.synthetic import SceneConfig, make_scene  # noqa: E402
from siren_ns.geometry import metrics  # noqa: E402
from siren_ns.geometry.sh_rotation import sh_to_rgb  # noqa: E402
from siren_ns.geometry.sim3 import Sim3  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    gmap = make_scene(SceneConfig(n_gaussians=12_000, seed=3))
    return gmap, gmap.means.double(), sh_to_rgb(gmap.sh_dc).clamp(0, 1).double()


def _pair(scene, T: Sim3, seed: int = 0):
    """Two different 70 % subsets of the scene; the source expressed in a frame where T_target_source = T."""
    _, x, c = scene
    g = torch.Generator().manual_seed(seed)
    si, ti = torch.rand(len(x), generator=g) < 0.7, torch.rand(len(x), generator=g) < 0.7
    return T.inverse().apply(x[si]), c[si], x[ti], c[ti]


def _errors(T_est: Sim3, T: Sim3, src, tgt):
    lo, hi = robust_box(tgt)
    ext = (hi - lo).norm().item()
    return (
        metrics.rotation_error_deg(T_est.R, T.R),
        metrics.translation_error_pct(T_est, T, src, ext),
        metrics.scale_error_pct(T_est, T),
    )


def _by_name(results):
    return {r.name: r for r in results}


def test_robust_box_matches_gaussian_map(scene):
    gmap, x, _ = scene
    lo, hi = robust_box(x.float().numpy(), 2.0)
    lo_ref, hi_ref = gmap.robust_box(2.0)
    torch.testing.assert_close(lo, lo_ref, rtol=0, atol=1e-6)
    torch.testing.assert_close(hi, hi_ref, rtol=0, atol=1e-6)
    N = normalising_transform(x)
    y = N.apply(x)
    lo_n, hi_n = robust_box(y)
    assert abs((hi_n - lo_n).norm().item() - 1.0) < 1e-9
    torch.testing.assert_close((lo_n + hi_n) / 2, torch.zeros(3, dtype=torch.float64), rtol=0, atol=1e-9)


def test_to_original_frames_is_exact():
    g = torch.Generator().manual_seed(7)
    T = Sim3.random(g, scale_range=(0.2, 5.0), max_translation=50.0)
    N_src = normalising_transform(torch.randn(500, 3, generator=g, dtype=torch.float64) * 3 + 10)
    N_tgt = normalising_transform(torch.randn(700, 3, generator=g, dtype=torch.float64) * 0.1 - 4)
    T_norm = (N_tgt @ T @ N_src.inverse()).matrix().numpy()
    back = to_original_frames(T_norm, N_src, N_tgt)
    torch.testing.assert_close(back.matrix(), T.matrix(), rtol=0, atol=1e-9)
    # identity between normalised clouds of the same cloud is the identity
    ident = to_original_frames(np.eye(4), N_src, N_src)
    torch.testing.assert_close(ident.matrix(), torch.eye(4, dtype=torch.float64), rtol=0, atol=1e-12)


def test_identical_clouds_give_identity(scene):
    _, x, c = scene
    (r,) = run_open3d_baselines(x, c, x.numpy(), c.numpy(), methods=[ICP_POINT_TO_PLANE])
    assert r.error is None
    torch.testing.assert_close(r.T_target_source.matrix(), torch.eye(4, dtype=torch.float64), rtol=0, atol=1e-6)


def test_classical_pipeline_recovers_rigid_transform(scene):
    R = Sim3.random(torch.Generator().manual_seed(11)).R  # arbitrary rotation
    T = Sim3(1.0, R, torch.tensor([12.0, -7.0, 30.0]))
    src, sc, tgt, tc = _pair(scene, T)
    res = _by_name(run_open3d_baselines(src, sc, tgt, tc, methods=[CLASSICAL_PIPELINE, RANSAC_FPFH]))
    assert set(res) == {CLASSICAL_PIPELINE, RANSAC_FPFH}
    r = res[CLASSICAL_PIPELINE]
    assert r.error is None and r.seconds > 0
    re, te, se = _errors(r.T_target_source, T, src, tgt)
    assert re < 2.0 and te < 1.0 and se < 1.0, (re, te, se)


def test_true_scale_variants(scene):
    g = torch.Generator().manual_seed(5)
    T = Sim3(2.5, Sim3.random(g).R, torch.tensor([-3.0, 4.0, 1.0]))
    src, sc, tgt, tc = _pair(scene, T, seed=1)
    out = run_open3d_baselines(src, sc, tgt, tc, true_scale=T.s, methods=[RANSAC_FPFH, CLASSICAL_PIPELINE])
    assert [r.name for r in out] == [RANSAC_FPFH, CLASSICAL_PIPELINE, RANSAC_FPFH + "+true-scale", CLASSICAL_PIPELINE + "+true-scale"]
    res = _by_name(out)
    # a rigid method handed the true scale returns exactly that scale in the original frames
    assert res[RANSAC_FPFH + "+true-scale"].error is None
    assert abs(res[RANSAC_FPFH + "+true-scale"].T_target_source.s - T.s) < 1e-9
    # without it, the scale is only the ratio of the robust extents (the two subsets: close to the truth)
    assert abs(res[RANSAC_FPFH].T_target_source.s / T.s - 1) < 0.05
    for name in (CLASSICAL_PIPELINE, CLASSICAL_PIPELINE + "+true-scale"):
        re, te, se = _errors(res[name].T_target_source, T, src, tgt)
        assert re < 2.0 and te < 1.0 and se < 1.0, (name, re, te, se)


def test_method_failure_is_captured(scene, monkeypatch):
    _, x, c = scene

    def boom(*args, **kwargs):
        raise RuntimeError("synthetic failure")

    monkeypatch.setitem(bl.METHODS, RANSAC_FPFH, boom)
    res = _by_name(run_open3d_baselines(x, c, x, c, methods=[RANSAC_FPFH, ICP_POINT_TO_PLANE], true_scale=1.0))
    for name in (RANSAC_FPFH, RANSAC_FPFH + "+true-scale"):
        assert res[name].error is not None and "synthetic failure" in res[name].error
        torch.testing.assert_close(res[name].T_target_source.matrix(), torch.eye(4, dtype=torch.float64))
    assert res[ICP_POINT_TO_PLANE].error is None


def test_degenerate_cloud_is_an_error_not_an_exception():
    pts = np.ones((50, 3))
    out = run_open3d_baselines(pts, np.full((50, 3), 0.5), np.random.default_rng(0).normal(size=(50, 3)), np.full((50, 3), 0.5))
    assert [r.name for r in out] == list(ALL_METHODS)
    assert all(r.error is not None and "degenerate" in r.error for r in out)
    with pytest.raises(ValueError):
        run_open3d_baselines(pts[:, :2], pts, pts, pts)
    with pytest.raises(ValueError):
        run_open3d_baselines(pts, pts, pts, pts, methods=["no-such-method"])


def test_seeded_ransac_is_reproducible(scene):
    T = Sim3(1.0, Sim3.random(torch.Generator().manual_seed(2)).R, torch.tensor([1.0, 2.0, 3.0]))
    src, sc, tgt, tc = _pair(scene, T, seed=2)
    cfg = BaselineConfig(ransac_max_iteration=20_000)
    a = run_open3d_baselines(src, sc, tgt, tc, seed=4, methods=[RANSAC_FPFH], cfg=cfg)[0]
    b = run_open3d_baselines(src, sc, tgt, tc, seed=4, methods=[RANSAC_FPFH], cfg=cfg)[0]
    assert a.error is None and b.error is None
    torch.testing.assert_close(a.T_target_source.matrix(), b.T_target_source.matrix(), rtol=0, atol=0)
    assert math.isclose(a.fitness, b.fitness)
