"""Geometric polish: robust scaled ICP on the Gaussian centres of the overlap, started from the coarse result.

Coarse semantic matches are part-accurate; ICP makes the alignment point-accurate where the maps overlap.
It is kept only if it does not make the alignment worse (`alignment_cost`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.closed_form import solve_sim3
from siren_ns.registration.neighbours import NearestNeighbours


@dataclass
class PolishConfig:
    """Robust scaled ICP; distances are fractions of the target map's robust extent."""

    enabled: bool = True
    """Run the polish after the coarse solve."""
    iterations: int = 30
    """ICP iterations."""
    start_distance: float = 0.05
    """Pairs farther apart than this are ignored in the first iteration..."""
    end_distance: float = 0.005
    """...shrinking geometrically to this by half-way, then kept."""
    use_features: bool = True
    """Weight each closest-point pair by the cosine of its two features (when both maps have features)."""


@dataclass
class PolishResult:
    T_target_source: Sim3
    accepted: bool
    """Whether the polished transform replaced the coarse one."""
    score_before: float
    score_after: float
    """`alignment_cost` of the coarse and the polished transform (lower is better)."""


def alignment_cost(target: NearestNeighbours, source_points: Tensor, T: Sim3, distance: float) -> float:
    """Mean over source points of min(d, distance)² / distance², d the distance to the nearest target point
    under T: the robust objective ICP lowers; 1 where the maps do not overlap."""
    d, _ = target.query(T.apply(source_points), distance)
    return float((d.clamp(max=distance) / distance).pow(2).mean())


def polish_icp(source_points: Tensor, target_points: Tensor, T_init: Sim3, target_extent: float, cfg: PolishConfig,
               source_features: Tensor | None = None, target_features: Tensor | None = None,
               target: NearestNeighbours | None = None) -> PolishResult:
    """source_points: [N, 3], target_points: [M, 3]; features: [N, D], [M, D] unit, or None; all on one device,
    where the iterations run (float64). target: the caller's search over target_points, if it has one."""
    src, tgt = source_points.double(), target_points.double()
    target = NearestNeighbours(tgt) if target is None else target
    end = cfg.end_distance * target_extent
    T = T_init
    half = max(cfg.iterations // 2, 1)
    for k in range(cfg.iterations):
        tau = target_extent * cfg.start_distance * (cfg.end_distance / cfg.start_distance) ** min(k / half, 1.0)
        x = T.apply(src)
        d, j = target.query(x, tau)
        ok = d < tau
        if ok.sum() < 10:
            break
        d_ok, j_ok = d[ok], j[ok]
        w = (1 - (d_ok / tau) ** 2) ** 2  # Tukey's biweight
        if cfg.use_features and source_features is not None and target_features is not None:
            w = w * (source_features[ok] * target_features[j_ok]).sum(-1).double().clamp_min(0)
        s, R, t = solve_sim3(x[ok][None], tgt[j_ok][None], w[None])
        if not (torch.isfinite(s[0]) and s[0] > 0):  # no weight left (features that all disagree)
            break
        step = Sim3(float(s[0]), R[0], t[0])
        T = step @ T
        if abs(step.s - 1) < 1e-7 and (step.R - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-7 and \
                step.t.norm() < 1e-6 * target_extent:
            break
    before = alignment_cost(target, src, T_init, end)
    after = alignment_cost(target, src, T, end)
    accepted = after <= before
    return PolishResult(T if accepted else T_init, accepted, before, after)
