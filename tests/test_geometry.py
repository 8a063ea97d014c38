"""Sim(3), quaternions, real-SH rotation (checked with gsplat's own SH evaluation) and metrics."""

from __future__ import annotations

import math

import pytest
import torch
from gsplat.cuda._torch_impl import _spherical_harmonics

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry import Sim3, quat_multiply, quat_to_rotmat, rotate_sh, rotmat_to_quat, sh_basis, wigner_d_real
from siren_ns.geometry.metrics import rotation_error_deg, scale_error_pct, translation_error_pct

from conftest import random_map


def _rot(seed):
    return quat_to_rotmat(torch.randn(4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64))


def test_quaternion_roundtrip_and_product():
    q = torch.randn(500, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    R = quat_to_rotmat(q)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(500, 3, 3))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(500, dtype=torch.float64))
    torch.testing.assert_close(quat_to_rotmat(rotmat_to_quat(R)), R)
    q2 = torch.randn(500, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(quat_to_rotmat(quat_multiply(q, q2)), R @ quat_to_rotmat(q2))
    # Near-180° rotations take another branch of the conversion.
    R180 = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(quat_to_rotmat(rotmat_to_quat(R180)), R180)


def test_our_sh_basis_is_gsplats():
    dirs = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    Y = sh_basis(3, dirs)
    for k in range(16):
        coeffs = torch.zeros(200, 16, 3, dtype=torch.float64)
        coeffs[:, k, 0] = 1
        torch.testing.assert_close(_spherical_harmonics(3, dirs, coeffs)[:, 0], Y[:, k])


@pytest.mark.parametrize("degree", [1, 2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_rotated_sh_colour_matches_gsplat_evaluation(degree, seed):
    """c'(R d) == c(d) under gsplat's SH evaluation, for random coefficients of every band."""
    g = torch.Generator().manual_seed(seed)
    n, K = 64, (degree + 1) ** 2
    coeffs = torch.randn(n, K, 3, dtype=torch.float64, generator=g)
    R = _rot(100 + seed)
    rotated = coeffs.clone()
    rotated[:, 1:] = rotate_sh(coeffs[:, 1:], R)
    dirs = torch.randn(n, 3, dtype=torch.float64, generator=g)
    before = _spherical_harmonics(degree, dirs, coeffs)
    after = _spherical_harmonics(degree, dirs @ R.T, rotated)
    torch.testing.assert_close(after, before, atol=1e-10, rtol=1e-10)


def test_wigner_d_is_a_representation():
    R1, R2 = _rot(1), _rot(2)
    for D1, D2, D12 in zip(wigner_d_real(R1, 3), wigner_d_real(R2, 3), wigner_d_real(R1 @ R2, 3)):
        torch.testing.assert_close(D12, D1 @ D2, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(D1 @ D1.T, torch.eye(D1.shape[0], dtype=torch.float64), atol=1e-10, rtol=0)
    for D in wigner_d_real(torch.eye(3, dtype=torch.float64), 3):
        torch.testing.assert_close(D, torch.eye(D.shape[0], dtype=torch.float64), atol=1e-12, rtol=0)


def test_rotate_sh_rejects_bad_shapes():
    with pytest.raises(ValueError, match="expected 0, 3, 8 or 15"):
        rotate_sh(torch.zeros(2, 5, 3), torch.eye(3))


def test_sim3_algebra_and_json():
    g = torch.Generator().manual_seed(0)
    A, B = Sim3.random(g, max_translation=100), Sim3.random(g)
    x = torch.randn(20, 3, dtype=torch.float64, generator=g)
    torch.testing.assert_close((A @ B).apply(x), A.apply(B.apply(x)))
    torch.testing.assert_close(A.inverse().apply(A.apply(x)), x)
    torch.testing.assert_close((A @ B).matrix(), A.matrix() @ B.matrix())
    C = Sim3.from_matrix(A.matrix())
    assert math.isclose(C.s, A.s, rel_tol=1e-12)
    torch.testing.assert_close(C.R, A.R)
    D = Sim3.from_json(A.to_json())  # exact: JSON keeps every bit of a float64
    assert D.s == A.s and torch.equal(D.R, A.R) and torch.equal(D.t, A.t)
    with pytest.raises(ValueError):
        Sim3(-1.0, torch.eye(3), torch.zeros(3))


def test_sim3_apply_to_poses_keeps_camera_frame_points_fixed():
    g = torch.Generator().manual_seed(3)
    T = Sim3.random(g)
    c2w = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
    c2w[:, :3, :3] = quat_to_rotmat(torch.randn(4, 4, generator=g, dtype=torch.float64))
    c2w[:, :3, 3] = torch.randn(4, 3, generator=g, dtype=torch.float64)
    x_world = torch.randn(4, 3, generator=g, dtype=torch.float64)
    # A world point's camera-frame coordinates scale by s: the image (pinhole) is unchanged.
    x_cam = torch.einsum("cij,cj->ci", c2w[:, :3, :3].transpose(1, 2), x_world - c2w[:, :3, 3])
    moved = T.apply_to_poses(c2w)
    x_cam2 = torch.einsum("cij,cj->ci", moved[:, :3, :3].transpose(1, 2), T.apply(x_world) - moved[:, :3, 3])
    torch.testing.assert_close(x_cam2, T.s * x_cam)


def test_gaussian_map_transformed_covariances_and_extent():
    gmap = random_map(100, seed=0).to("cpu")
    T = Sim3.random(torch.Generator().manual_seed(5))
    moved = gmap.transformed(T)

    def covs(m: GaussianMap):
        R = quat_to_rotmat(m.quats.double())
        S = m.scales.double()
        return R @ torch.diag_embed(S**2) @ R.transpose(1, 2)

    torch.testing.assert_close(covs(moved), T.s**2 * T.R @ covs(gmap) @ T.R.T, atol=1e-9, rtol=1e-5)
    torch.testing.assert_close(moved.means.double(), T.apply(gmap.means.double()), atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(moved.opacity_logits, gmap.opacity_logits)
    assert math.isclose(moved.robust_extent(), T.s * gmap.robust_extent(), rel_tol=0.05)


def test_robust_extent_ignores_floaters():
    gmap = random_map(2000, seed=1, spread=1.0)
    base = gmap.robust_extent()
    far = random_map(20, seed=2, spread=1000.0)
    assert gmap.robust_extent() == base
    assert GaussianMap.concat([gmap, far]).robust_extent() < 1.2 * base


def test_select_concat_pad_sh_and_features():
    a = random_map(10, sh_degree=3, n_features=4, seed=0)
    b = random_map(5, sh_degree=1, n_features=4, seed=1)
    c = GaussianMap.concat([a, b])
    assert len(c) == 15 and c.sh_degree == 3 and c.features.shape == (15, 4) and c.features.dtype == torch.float16
    torch.testing.assert_close(c.sh_rest[10:, :3], b.sh_rest)
    assert torch.all(c.sh_rest[10:, 3:] == 0)
    sub = c.select(torch.tensor([0, 12]))
    assert len(sub) == 2 and sub.features.shape == (2, 4)
    with pytest.raises(ValueError, match="only some carry features"):
        GaussianMap.concat([a, random_map(3, seed=2)])
    with pytest.raises(ValueError, match="shape"):
        GaussianMap(a.means, a.quats[:, :3], a.log_scales, a.opacity_logits, a.sh_dc, a.sh_rest)


def test_metrics():
    R = quat_to_rotmat(torch.tensor([math.cos(0.5 * math.radians(7)), 0, 0, math.sin(0.5 * math.radians(7))], dtype=torch.float64))
    assert math.isclose(rotation_error_deg(R, torch.eye(3)), 7.0, rel_tol=1e-9)
    T = Sim3(2.0, torch.eye(3), torch.zeros(3))
    T_est = Sim3(2.2, torch.eye(3), torch.tensor([1.0, 0, 0]))
    assert math.isclose(scale_error_pct(T_est, T), 10.0, rel_tol=1e-9)
    x = torch.zeros(4, 3)
    assert math.isclose(translation_error_pct(T_est, T, x, target_extent=10.0), 10.0, rel_tol=1e-9)
    assert translation_error_pct(T, T, torch.randn(9, 3), 1.0) == 0
