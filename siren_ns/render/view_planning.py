"""Cameras planned from a map alone: no capture poses, and no known up direction."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.render.cameras import PinholeCameras, intrinsics, look_at, ring_cameras


def principal_frame(points: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Centre [3] and rotation [3, 3] (columns by decreasing spread; the third is the least-spread axis: for a
    room or a scene on the ground, the vertical), and the robust box (lo [3], hi [3]) in that frame."""
    m = points.double()
    sub = m[torch.randperm(len(m), generator=torch.Generator().manual_seed(0))[:200_000]]
    q = torch.tensor([0.02, 0.98], dtype=torch.float64)
    lo, hi = torch.quantile(sub, q, dim=0)
    inside = ((sub >= lo) & (sub <= hi)).all(-1)
    centre = (lo + hi) / 2
    _, vecs = torch.linalg.eigh(torch.cov((sub[inside] - centre).T))
    R = vecs.flip(-1).contiguous()
    if torch.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    local = (sub - centre) @ R
    lo_l, hi_l = torch.quantile(local, q, dim=0)
    c_l = (lo_l + hi_l) / 2
    return centre + R @ c_l, R, lo_l - c_l, hi_l - c_l


def plan_views(gmap: GaussianMap, n_outside: int, n_inside: int, width: int, height: int,
               fov_x_deg: float = 60.0, distance: float = 0.7) -> PinholeCameras:
    """Rings around the map's least-spread axis, from both sides of it, looking inwards (at `distance` times
    the robust box diagonal), then views from the centre looking outwards (for maps seen from inside).
    Interleaved, so any prefix covers the map evenly."""
    centre, R, lo, hi = principal_frame(gmap.means)
    radius = distance * (hi - lo).norm().item()
    rings = ring_cameras(torch.zeros(3, dtype=torch.float64), radius, n_outside, width, height, fov_x_deg,
                         elevations_deg=(30.0, -30.0, 55.0, -55.0), seed=0) if n_outside > 0 else None
    c2w = [rings.c2w.double()] if rings is not None else []
    if n_inside > 0:
        az = torch.linspace(0, 2 * math.pi, n_inside + 1, dtype=torch.float64)[:-1]
        targets = radius * torch.stack((torch.cos(az), torch.sin(az), torch.zeros_like(az)), -1)
        c2w.append(look_at(torch.zeros_like(targets), targets, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)))
    c2w = torch.cat(c2w)
    key = [i / max(n_outside, 1) for i in range(n_outside)] + [(i + 0.5) / n_inside for i in range(n_inside)]
    order = sorted(range(len(c2w)), key=lambda i: key[i])
    to_world = torch.eye(4, dtype=torch.float64)
    to_world[:3, :3], to_world[:3, 3] = R, centre
    c2w = (to_world @ c2w[order]).float()
    K = intrinsics(fov_x_deg, width, height).expand(len(c2w), 3, 3).clone()
    return PinholeCameras(c2w, K, width, height)
