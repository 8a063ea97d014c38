"""SIREN's closed-form weighted Sim(3) (shared/SIREN.md §3), batched, with the optional covariance term.

    minimise over s, R, t:  ½ Σ w_k ( ‖s R p_k + t − q_k‖² + λ ‖s R Ȟp_k − Ȟq_k‖²_F ),   Ȟ = H Λ

λ = 0 is weighted Umeyama. Ȟ is defined only up to a signed axis permutation; `resolve_axis_labels`
chooses, per pair, the labelling of Ȟp that agrees best with Ȟq under a rotation hypothesis.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor

from siren_ns.geometry.quaternions import quat_to_rotmat


def solve_sim3(p: Tensor, q: Tensor, w: Tensor | None = None, Hp: Tensor | None = None, Hq: Tensor | None = None,
               cov_weight: float = 0.0) -> tuple[Tensor, Tensor, Tensor]:
    """Closed-form minimiser for B independent problems of N pairs.

    p, q: [B, N, 3] source and target points; w: [B, N] weights (negative ones are clamped to 0; None: all 1);
    Hp, Hq: [B, N, 3, 3] factors H Λ of the covariances (only with cov_weight > 0).
    -> s [B], R [B, 3, 3] (a proper rotation), t [B, 3] such that q ≈ s R p + t.
    """
    w = torch.ones(p.shape[:2], dtype=p.dtype, device=p.device) if w is None else w.clamp_min(0)
    wsum = w.sum(-1, keepdim=True).clamp_min(torch.finfo(p.dtype).tiny)
    mu_p = (w[..., None] * p).sum(1) / wsum
    mu_q = (w[..., None] * q).sum(1) / wsum
    pc, qc = p - mu_p[:, None], q - mu_q[:, None]
    M = torch.einsum("bn,bni,bnj->bij", w, qc, pc)  # Q̌ W P̌ᵀ
    denom = (w * pc.pow(2).sum(-1)).sum(-1)
    if cov_weight > 0:
        M = M + cov_weight * torch.einsum("bn,bnik,bnjk->bij", w, Hq, Hp)  # Σ w Ȟq Ȟpᵀ
        denom = denom + cov_weight * (w * Hp.pow(2).sum((-2, -1))).sum(-1)
    U, S, Vh = torch.linalg.svd(M)
    d = torch.sign(det3(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    theta = torch.ones_like(S)
    theta[:, 2] = d
    R = U @ (theta[..., None] * Vh)
    s = (theta * S).sum(-1) / denom.clamp_min(torch.finfo(p.dtype).tiny)
    t = mu_q - s[:, None] * torch.einsum("bij,bj->bi", R, mu_p)
    return s, R, t


def det3(A: Tensor) -> Tensor:
    """Determinants of [..., 3, 3] matrices by the cofactor rule: element-wise kernels on any device (on a GPU
    `torch.linalg.det` of a few 3×3 matrices took 1.9 ms a call, most of the ICP polish's solve)."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _signed_permutations() -> Tensor:
    """The 24 signed permutation matrices with determinant +1: [24, 3, 3]."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            G = torch.zeros(3, 3, dtype=torch.float64)
            for col, (row, sg) in enumerate(zip(perm, signs)):
                G[row, col] = sg
            if torch.linalg.det(G) > 0:
                mats.append(G)
    return torch.stack(mats)


SIGNED_PERMUTATIONS = _signed_permutations()


def resolve_axis_labels(Hp: Tensor, Hq: Tensor, R: Tensor) -> Tensor:
    """Relabel each Ȟp = H Λ (columns permuted and sign-flipped together, the covariance unchanged) to agree
    best with Ȟq once rotated by R: argmin over the 24 G of ‖R Ȟp G − Ȟq‖_F (scale does not change the argmin
    of the cross term, and ‖Ȟp G‖ = ‖Ȟp‖).

    Hp, Hq: [B, N, 3, 3]; R: [B, 3, 3] -> Hp relabelled [B, N, 3, 3].
    """
    C = torch.einsum("bij,bnjk,bnil->bnkl", R, Hp, Hq)  # (R Ȟp)ᵀ Ȟq
    G = SIGNED_PERMUTATIONS.to(Hp)
    score = torch.einsum("gkl,bnkl->bng", G, C)  # tr(Gᵀ C)
    best = G[score.argmax(-1)]  # [B, N, 3, 3]
    return Hp @ best


def covariance_factors(quats: Tensor, log_scales: Tensor) -> Tensor:
    """Ȟ = H Λ per Gaussian. quats: [N, 4] wxyz (any norm), log_scales: [N, 3] -> [N, 3, 3]"""
    return quat_to_rotmat(quats.to(torch.float64)) * log_scales.to(torch.float64).exp()[:, None, :]
