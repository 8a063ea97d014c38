"""Registration error metrics used by every benchmark (see README, "Metrics")."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from siren_ns.geometry.sim3 import Sim3


def rotation_error_deg(R_est: Tensor, R_true: Tensor) -> float:
    """RE: geodesic angle arccos((tr(R̂ᵀR) − 1)/2) in degrees."""
    M = torch.as_tensor(R_est, dtype=torch.float64).T @ torch.as_tensor(R_true, dtype=torch.float64)
    c = ((torch.trace(M) - 1) / 2).clamp(-1.0, 1.0)
    return math.degrees(torch.arccos(c).item())


def translation_error_pct(T_est: Sim3, T_true: Sim3, source_points: Tensor, target_extent: float) -> float:
    """TE: RMS over source points of ‖T̂x − Tx‖, as a percentage of the target's robust extent.

    source_points: [N, 3] in the source frame; target_extent: diagonal length in the target frame.
    """
    x = torch.as_tensor(source_points, dtype=torch.float64)
    d = T_est.apply(x) - T_true.apply(x)
    return 100.0 * d.pow(2).sum(-1).mean().sqrt().item() / target_extent


def scale_error_pct(T_est: Sim3, T_true: Sim3) -> float:
    """SE: |ŝ/s − 1| in percent."""
    return 100.0 * abs(T_est.s / T_true.s - 1.0)


def registration_errors(T_est: Sim3, T_true: Sim3, source_points: Tensor, target_extent: float) -> dict:
    """{"RE_deg", "TE_pct", "SE_pct"} of an estimate against the truth (source_points: [N, 3] for TE)."""
    return {"RE_deg": rotation_error_deg(T_est.R, T_true.R),
            "TE_pct": translation_error_pct(T_est, T_true, source_points, target_extent),
            "SE_pct": scale_error_pct(T_est, T_true)}


def raw_translation_error(T_est: Sim3, T_true: Sim3) -> float:
    """‖t̂ − t‖: depends on where the source origin lies; reported only beside TE."""
    return (T_est.t - T_true.t).norm().item()
