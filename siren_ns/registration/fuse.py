"""Fusion: each map moved into the reference frame (SH rotated), the overlap drawn once, and concatenated."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.neighbours import NearestNeighbours
from siren_ns.render.visibility import DepthBuffers, seen_most_by_own


@dataclass
class FuseConfig:
    """How the registered maps are merged."""

    dedupe_radius: float = 0.005
    """Drop source Gaussians whose centre lies within this distance (fraction of the target's robust extent)
    of a target Gaussian's: the overlap is then drawn by the target alone. 0 keeps both maps whole. Measured
    against 0 at photos no run trained on, two real fox pairs: +1.0 and +1.45 dB fused, +0.28 and +0.08 dB
    after 200 finetuning iterations, 33–39 % fewer Gaussians; generated easy and hard pairs, 5 seeds each,
    against a reference of the whole scene (`scripts/bench_dedupe.py`): +0.03 to +0.09 dB on every pair."""
    coverage: bool = True
    """Where maps overlap, keep each place from the map whose own training cameras saw it most: a Gaussian is
    dropped when another map's cameras saw its centre in more views than its own map's cameras did (a view
    sees a point inside its image unless the point lies behind that map's surface, rendered there, by more
    than `coverage_tolerance` of the depth). Needs the maps' training cameras (nerfstudio runs whose dataset
    is found, or map files with 3DGS's cameras.json beside them); a map without them keeps all its Gaussians
    and claims no place. Applied before the dedupe radius."""
    coverage_tolerance: float = 0.1
    """How far behind a map's rendered surface, as a fraction of its depth, a point still counts as seen."""
    coverage_resolution: int = 240
    """Longer side, in pixels, of the depth renders at each training camera."""


def best_seen(maps: Sequence[GaussianMap], T_ref_map: Sequence[Sim3], buffers: Sequence[Optional[DepthBuffers]],
              tolerance: float) -> list[Tensor]:
    """Per map, [N_k] bool: its Gaussians that no other map's cameras saw in more views than its own did.

    T_ref_map[k] moves map k into a common frame; buffers[k] are map k's depth renders at its own cameras, in its
    frame (None: no cameras; such a map keeps everything and claims nothing).
    """
    keep = []
    for k, m in enumerate(maps):
        others = [(T_ref_map[j].inverse() @ T_ref_map[k], buffers[j]) for j in range(len(maps))
                  if j != k and buffers[j] is not None]
        if buffers[k] is None or not others:
            keep.append(torch.ones(len(m), dtype=torch.bool))
        else:
            keep.append(seen_most_by_own(m.means, buffers[k], others, tolerance)[1])
    return keep


def fuse(target: GaussianMap, source: GaussianMap, T_target_source: Sim3, cfg: FuseConfig,
         device: str = "cpu") -> tuple[GaussianMap, int]:
    """-> (fused map in the target frame, number of source Gaussians dropped as duplicates); the dedupe
    radius's neighbour search on `device`."""
    moved = source.transformed(T_target_source)
    dropped = 0
    if cfg.dedupe_radius > 0:
        r = cfg.dedupe_radius * target.robust_extent()
        dev = torch.device(device)
        d, _ = NearestNeighbours(target.means.double().to(dev)).query(moved.means.double().to(dev), r)
        keep = (d >= r).cpu()
        dropped = int((~keep).sum())
        moved = moved.select(keep)
    if (target.features is None) != (moved.features is None) or (
            target.features is not None and target.features.shape[1] != moved.features.shape[1]):
        target, moved = target.without_features(), moved.without_features()
    fused = GaussianMap.concat([target, moved])
    fused.extra = {"fused_from": [target.source, source.source]}
    return fused, dropped

