"""Rotations as axis-angle vectors (the rotation by |w| radians about w / |w|)."""

from __future__ import annotations

import torch
from torch import Tensor


def skew(w: Tensor) -> Tensor:
    """[..., 3] -> [..., 3, 3], so that skew(a) @ b = a × b."""
    zero = torch.zeros_like(w[..., 0])
    return torch.stack((zero, -w[..., 2], w[..., 1], w[..., 2], zero, -w[..., 0], -w[..., 1], w[..., 0], zero),
                       -1).reshape(*w.shape[:-1], 3, 3)


def axis_angle_to_rotmat(w: Tensor) -> Tensor:
    """Rodrigues' formula, differentiable at 0 (forward- and reverse-mode): w [..., 3] -> [..., 3, 3]."""
    K = skew(w)
    theta2 = (w * w).sum(-1)[..., None, None]
    small = theta2 < 1e-12
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / (theta * theta))
    return torch.eye(3, dtype=w.dtype, device=w.device) + a * K + b * (K @ K)
