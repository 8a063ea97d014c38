"""Cameras of one submap, in that submap's own frame: at and near its training cameras where it has them (where
the submap is reliable), else orbits (rings) plus random views."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.axis_angle import axis_angle_to_rotmat
from siren_ns.render.cameras import PinholeCameras, intrinsics, look_at
from siren_ns.registration.content import ContentConfig, content_mask
from siren_ns.render.view_planning import cameras_resampled, plan_views, principal_frame, spread_cameras


@dataclass
class ViewPlanConfig:
    """Which views are rendered from each submap."""

    at_training_cameras: bool = True
    """A submap with training cameras (a nerfstudio run whose dataset is found, a .ply with cameras.json) is
    rendered at them, `orbit + inside + random` views in all: each camera once (a spread subset when there are
    more), then copies of them moved by up to `jitter_deg` and `jitter_distance`. Its renders there are what it
    was trained to reproduce; seen from elsewhere (behind a wall, from above a table) a submap shows what no photo
    constrained, and finetuning on that teaches the fused map its artefacts. Maps without cameras get orbits and
    random views."""
    jitter_deg: float = 5.0
    """Largest rotation of a jittered copy of a training camera, degrees."""
    jitter_distance: float = 0.03
    """Largest displacement of a jittered copy, as a fraction of the submap's robust box diagonal."""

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
    content: ContentConfig = field(default_factory=ContentConfig)
    """Views are planned around a submap's content box where a sparse background shell surrounds it (as
    `ns-siren-register` registers it), so that they see the scene, not the shell, at the planned distances."""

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


def training_camera_views(training, n: int, width: int, height: int, diag: float, jitter_deg: float,
                          jitter_distance: float, seed: int = 0) -> PinholeCameras:
    """n views at a map's training cameras (`TrainingCameras`): each once, in `spread_cameras` order, then
    copies moved by a random rotation of up to `jitter_deg` about the camera centre and a random displacement of
    up to `jitter_distance` × `diag`; each with its own field of view, all at about `width` × `height` pixels
    (`cameras_resampled`), or at their own size where that is smaller (a map is not sharper than its photos)."""
    order = spread_cameras(training.c2w, len(training))
    idx = order.repeat(math.ceil(n / len(order)))[:n]
    c2w = training.c2w.double()[idx].clone()
    extra = torch.arange(n) >= len(order)
    m = int(extra.sum())
    if m:
        g = torch.Generator().manual_seed(seed)
        w = torch.nn.functional.normalize(torch.randn(m, 3, generator=g, dtype=torch.float64), dim=-1)
        w = w * math.radians(jitter_deg) * torch.rand(m, 1, generator=g, dtype=torch.float64)
        d = torch.nn.functional.normalize(torch.randn(m, 3, generator=g, dtype=torch.float64), dim=-1)
        d = d * jitter_distance * diag * torch.rand(m, 1, generator=g, dtype=torch.float64)
        c2w[extra, :3, :3] = axis_angle_to_rotmat(w) @ c2w[extra, :3, :3]
        c2w[extra, :3, 3] += d
    own = int(training.size[idx[0]].prod())
    return cameras_resampled(c2w, training.K[idx], training.size[idx], min(width * height, own))


def plan_submap_views(gmap: GaussianMap, cfg: ViewPlanConfig, seed: int = 0, training=None) -> PinholeCameras:
    """In the map's own frame (around its content box: `cfg.content`), cfg.per_submap() cameras: with `training`
    (the map's `TrainingCameras`, or None) and `cfg.at_training_cameras`, `training_camera_views`; else the orbit
    and inside views of `plan_views` (oriented, so that submaps of one place are seen the same way up), then
    `cfg.random` random views."""
    mask, _ = content_mask(gmap, cfg.content)
    if mask is not None:
        gmap = gmap.select(mask)
    if training is not None and cfg.at_training_cameras and cfg.per_submap() > 0:
        _, _, lo, hi = principal_frame(gmap.means)
        return training_camera_views(training, cfg.per_submap(), cfg.width, cfg.height, float((hi - lo).norm()),
                                     cfg.jitter_deg, cfg.jitter_distance, seed)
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
