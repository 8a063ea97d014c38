"""Fusion: the source map moved into the target frame (SH rotated) and concatenated with the target."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3


@dataclass
class FuseConfig:
    """How the registered maps are merged."""

    dedupe_radius: float = 0.005
    """Drop source Gaussians whose centre lies within this distance (fraction of the target's robust extent)
    of a target Gaussian's: the overlap is then drawn by the target alone. 0 keeps both maps whole. Measured
    against 0 at photos no run trained on, two real fox pairs: +1.0 and +1.45 dB fused, +0.28 and +0.08 dB
    after 200 finetuning iterations, 33–39 % fewer Gaussians; generated easy and hard pairs, 5 seeds each,
    against a reference of the whole scene (`scripts/bench_dedupe.py`): +0.03 to +0.09 dB on every pair."""


def fuse(target: GaussianMap, source: GaussianMap, T_target_source: Sim3, cfg: FuseConfig) -> tuple[GaussianMap, int]:
    """-> (fused map in the target frame, number of source Gaussians dropped as duplicates)"""
    moved = source.transformed(T_target_source)
    dropped = 0
    if cfg.dedupe_radius > 0:
        from scipy.spatial import cKDTree

        r = cfg.dedupe_radius * target.robust_extent()
        d, _ = cKDTree(target.means.double().cpu().numpy()).query(moved.means.double().cpu().numpy(), k=1,
                                                                  distance_upper_bound=r)
        keep = torch.from_numpy(d >= r)
        dropped = int((~keep).sum())
        moved = moved.select(keep)
    if (target.features is None) != (moved.features is None) or (
            target.features is not None and target.features.shape[1] != moved.features.shape[1]):
        target, moved = target.without_features(), moved.without_features()
    fused = GaussianMap.concat([target, moved])
    fused.extra = {"fused_from": [target.source, source.source]}
    return fused, dropped

