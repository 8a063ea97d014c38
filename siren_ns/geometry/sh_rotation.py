"""Rotation of real spherical-harmonic colour coefficients (the 3DGS / gsplat basis).

A Gaussian's view-dependent colour is c(d) = Σ_k Y_k(d) a_k for unit view direction d.
Rotating the map by R must give c'(R d) = c(d), so band l transforms as
a'_l = D_l(R) a_l with Y_l(R d) D_l(R) = Y_l(d) for all d. Each band's function space is
closed under rotation, so D_l is found exactly by solving that identity on a fixed set of
well-spread directions (a small least-squares problem per band, float64).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

# Real-SH normalisation constants of the 3DGS basis (Sloan's ordering, as gsplat uses).
SH_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """Real SH basis values of the 3DGS convention up to `degree` (0–3).

    dirs: [..., 3] (normalised inside) -> [..., (degree + 1)**2]
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    d = torch.nn.functional.normalize(dirs, dim=-1)
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            _C2[0] * xy,
            _C2[1] * yz,
            _C2[2] * (2 * zz - xx - yy),
            _C2[3] * xz,
            _C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            _C3[0] * y * (3 * xx - yy),
            _C3[1] * xy * z,
            _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """Degree-0 SH coefficient of a view-independent colour (3DGS adds 0.5 after evaluation). [..., 3] -> [..., 3]"""
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(dc: Tensor) -> Tensor:
    """Inverse of `rgb_to_sh`. [..., 3] -> [..., 3]"""
    return dc * SH_C0 + 0.5


def _fibonacci_sphere(n: int) -> Tensor:
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    return torch.stack((torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)), -1)


_SAMPLE_DIRS = _fibonacci_sphere(64)


def wigner_d_real(R: Tensor, degree: int) -> list[Tensor]:
    """Per-band rotation matrices of the real SH coefficients.

    R: [3, 3] rotation -> list of `degree` matrices, band l of shape [2l+1, 2l+1] (float64),
    such that a'_l = D_l @ a_l satisfies c'(R d) = c(d).
    """
    R64 = R.detach().to(torch.float64).cpu()
    d = _SAMPLE_DIRS
    Y = sh_basis(degree, d)  # [S, K]
    Y_rot = sh_basis(degree, d @ R64.T)  # Y(R d)
    out = []
    for l in range(1, degree + 1):
        sl = slice(l * l, (l + 1) * (l + 1))
        out.append(torch.linalg.lstsq(Y_rot[:, sl], Y[:, sl]).solution)
    return out


def rotate_sh(sh_rest: Tensor, R: Tensor) -> Tensor:
    """Rotate the higher-band SH coefficients of every Gaussian by R.

    sh_rest: [N, K, 3] with K = (degree+1)**2 - 1 (bands 1..degree; band 0 is rotation-invariant)
    R: [3, 3] -> [N, K, 3]
    """
    K = sh_rest.shape[1]
    if K == 0:
        return sh_rest.clone()
    degree = {3: 1, 8: 2, 15: 3}.get(K)
    if degree is None:
        raise ValueError(f"sh_rest has {K} coefficients per channel; expected 0, 3, 8 or 15")
    blocks = wigner_d_real(R, degree)
    D = torch.block_diag(*blocks).to(sh_rest)  # [K, K]
    return torch.einsum("ij,njc->nic", D, sh_rest)
