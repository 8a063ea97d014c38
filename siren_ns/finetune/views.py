"""Cameras around one submap, in that submap's own frame: orbits (rings) plus random views."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from siren_ns.gaussians import GaussianMap
from siren_ns.render.cameras import PinholeCameras, intrinsics, look_at
from siren_ns.render.view_planning import plan_views, principal_frame


@dataclass
class ViewPlanConfig:
    """Which views are rendered from each submap."""

    orbit: int = 24
    """Views on rings around the submap's least-spread axis, from both sides, looking inwards."""
    inside: int = 0
    """Views from the submap's centre looking outwards (for maps seen from inside, such as rooms)."""
    random: int = 24
    """Views from random directions and distances, each looking at a random opaque Gaussian of the submap."""
    width: int = 320
    """Image width, pixels."""
    height: int = 240
    """Image height, pixels."""
    fov_x_deg: float = 60.0
    """Horizontal field of view, degrees."""
    orbit_distance: float = 0.7
    """Distance of the orbits from the submap's centre, as a fraction of its robust box diagonal."""
    random_distance: tuple[float, float] = (0.25, 0.8)
    """Range of the random views' distances from the Gaussian they look at, as fractions of that diagonal."""
    max_elevation_deg: float = 60.0
    """Random views lie within this angle of the submap's principal horizontal plane."""

    def per_submap(self) -> int:
        return self.orbit + self.inside + self.random


def random_views(gmap: GaussianMap, n: int, width: int, height: int, seed: int = 0, fov_x_deg: float = 60.0,
                 distance: tuple[float, float] = (0.25, 0.8), max_elevation_deg: float = 60.0,
                 min_opacity: float = 0.3) -> PinholeCameras:
    """n cameras, each looking at a random Gaussian of the map (opacity ≥ `min_opacity`, inside its 2-98 %
    box; any Gaussian when none is) from a random direction within `max_elevation_deg` of the principal
    horizontal plane (`principal_frame(..., oriented=True)`, whose third axis is the image's up) and a random
    distance (fractions of the robust box diagonal, uniform in `distance`). Camera-to-world, OpenCV axes."""
    g = torch.Generator().manual_seed(seed)
    _, R, lo_l, hi_l = principal_frame(gmap.means, oriented=True)
    diag = (hi_l - lo_l).norm().item()
    means = gmap.means.detach().cpu().double()
    lo, hi = gmap.robust_box()
    ok = (gmap.opacities.detach().cpu().reshape(-1) >= min_opacity) & ((means >= lo.double().cpu())
                                                                       & (means <= hi.double().cpu())).all(-1)
    candidates = ok.nonzero().reshape(-1)
    if len(candidates) == 0:
        candidates = torch.arange(len(means))
    targets = means[candidates[torch.randint(len(candidates), (n,), generator=g)]]
    az = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    s = math.sin(math.radians(max_elevation_deg))
    el = torch.asin((2 * torch.rand(n, generator=g, dtype=torch.float64) - 1) * s)  # uniform over the band's area
    local = torch.stack((torch.cos(el) * torch.cos(az), torch.cos(el) * torch.sin(az), torch.sin(el)), -1)
    d = distance[0] + (distance[1] - distance[0]) * torch.rand(n, 1, generator=g, dtype=torch.float64)
    eye = targets + diag * d * (local @ R.T)
    c2w = look_at(eye, targets, R[:, 2]).float()
    return PinholeCameras(c2w, intrinsics(fov_x_deg, width, height).expand(n, 3, 3).clone(), width, height)


def plan_submap_views(gmap: GaussianMap, cfg: ViewPlanConfig, seed: int = 0) -> PinholeCameras:
    """The orbit and inside views of `plan_views` (oriented, so that submaps of one place are seen the same
    way up), then `cfg.random` random views, in the map's own frame. -> cfg.per_submap() cameras"""
    parts = []
    if cfg.orbit + cfg.inside > 0:
        parts.append(plan_views(gmap, cfg.orbit, cfg.inside, cfg.width, cfg.height, cfg.fov_x_deg,
                                cfg.orbit_distance, oriented=True))
    if cfg.random > 0:
        parts.append(random_views(gmap, cfg.random, cfg.width, cfg.height, seed, cfg.fov_x_deg, cfg.random_distance,
                                  cfg.max_elevation_deg))
    if not parts:
        raise ValueError("no views planned: orbit, inside and random views are all 0")
    return PinholeCameras(torch.cat([p.c2w for p in parts]), torch.cat([p.K for p in parts]), cfg.width, cfg.height)
