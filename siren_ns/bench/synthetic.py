"""Seeded synthetic Gaussian-splat scenes: a textured floor and objects made of flat surface Gaussians."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from siren_ns.gaussians import SH_REST_SIZES, GaussianMap
from siren_ns.geometry.quaternions import rotmat_to_quat
from siren_ns.geometry.sh_rotation import rgb_to_sh



@dataclass
class SceneConfig:
    """A room-sized scene: a square floor with objects standing on it (z up)."""

    seed: int = 0
    """Seed of every random choice."""
    n_gaussians: int = 20_000
    """Approximate number of Gaussians in the scene."""
    n_objects: int = 8
    """Number of objects on the floor."""
    floor_size: float = 4.0
    """Side of the square floor, metres."""
    sh_degree: int = 3
    """SH degree of the colours; bands above 0 get small random view dependence."""
    view_dependence: float = 0.05
    """Standard deviation of the higher-band SH coefficients."""


def _frame_from_normals(n: Tensor, g: torch.Generator) -> Tensor:
    """Rotation matrices whose third column is the unit normal, random spin about it. n: [N, 3] -> [N, 3, 3]"""
    a = torch.randn(n.shape, generator=g, dtype=n.dtype)
    t1 = torch.nn.functional.normalize(a - (a * n).sum(-1, keepdim=True) * n, dim=-1)
    t2 = torch.linalg.cross(n, t1, dim=-1)
    return torch.stack((t1, t2, n), dim=-1)


def _texture(uv: Tensor, kind: int, base: Tensor, alt: Tensor, period: float) -> Tensor:
    """Procedural colours at surface coordinates. uv: [N, 2] -> [N, 3]"""
    if kind == 0:  # checker
        m = ((torch.floor(uv[:, 0] / period) + torch.floor(uv[:, 1] / period)) % 2)[:, None]
    elif kind == 1:  # stripes
        m = (torch.sin(2 * math.pi * uv[:, 0] / period)[:, None] > 0).to(uv.dtype)
    else:  # smooth rings
        m = (0.5 + 0.5 * torch.cos(2 * math.pi * uv.norm(dim=-1) / period))[:, None]
    return base * (1 - m) + alt * m


def _sample_object(kind: int, n: int, center: Tensor, size: float, g: torch.Generator):
    """Points, normals and surface coordinates on a box (0), sphere (1) or cylinder (2)."""
    if kind == 1:
        d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
        uv = torch.stack((torch.atan2(d[:, 1], d[:, 0]) * size, torch.acos(d[:, 2].clamp(-1, 1)) * size), -1)
        return center + size * d, d, uv
    if kind == 2:
        side = torch.rand(n, generator=g, dtype=torch.float64) < 0.8
        th = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
        h = torch.rand(n, generator=g, dtype=torch.float64) * 2 * size - size
        rr = size * torch.sqrt(torch.rand(n, generator=g, dtype=torch.float64))
        radial = torch.stack((torch.cos(th), torch.sin(th), torch.zeros_like(th)), -1)
        top = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(n, 3)
        p = torch.where(side[:, None], size * radial + h[:, None] * top, rr[:, None] * radial + size * top)
        nrm = torch.where(side[:, None], radial, top)
        uv = torch.where(side[:, None], torch.stack((th * size, h), -1), p[:, :2])
        return center + p, nrm, uv
    # box: pick a face, then a point on it
    face = torch.randint(0, 6, (n,), generator=g)
    axis, sign = face // 2, (face % 2) * 2 - 1
    p = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * size
    p[torch.arange(n), axis] = sign.to(torch.float64) * size
    nrm = torch.zeros(n, 3, dtype=torch.float64)
    nrm[torch.arange(n), axis] = sign.to(torch.float64)
    uv = torch.stack((p[torch.arange(n), (axis + 1) % 3], p[torch.arange(n), (axis + 2) % 3]), -1)
    return center + p, nrm, uv


def make_scene(cfg: SceneConfig = SceneConfig()) -> GaussianMap:
    """A seeded scene of flat, textured surface Gaussians (float32, CPU)."""
    g = torch.Generator().manual_seed(cfg.seed)
    half = cfg.floor_size / 2
    n_floor = cfg.n_gaussians // 3
    n_obj = (cfg.n_gaussians - n_floor) // max(cfg.n_objects, 1)
    pts, nrms, cols, spacing = [], [], [], []

    xy = (torch.rand(n_floor, 2, generator=g, dtype=torch.float64) * 2 - 1) * half
    pts.append(torch.cat((xy, torch.zeros(n_floor, 1, dtype=torch.float64)), -1))
    nrms.append(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(n_floor, 3))
    floor_a, floor_b = torch.tensor([0.55, 0.5, 0.45], dtype=torch.float64), torch.tensor([0.3, 0.28, 0.25], dtype=torch.float64)
    cols.append(_texture(xy, 0, floor_a, floor_b, cfg.floor_size / 8))
    spacing.append(torch.full((n_floor,), cfg.floor_size / math.sqrt(n_floor), dtype=torch.float64))

    for _ in range(cfg.n_objects):
        kind = int(torch.randint(0, 3, (1,), generator=g))
        size = 0.15 + 0.25 * float(torch.rand(1, generator=g))
        c_xy = (torch.rand(2, generator=g, dtype=torch.float64) * 2 - 1) * (half - 0.5)
        center = torch.cat((c_xy, torch.tensor([size], dtype=torch.float64)))
        p, nrm, uv = _sample_object(kind, n_obj, center, size, g)
        base, alt = torch.rand(3, generator=g, dtype=torch.float64), torch.rand(3, generator=g, dtype=torch.float64)
        tex = int(torch.randint(0, 3, (1,), generator=g))
        pts.append(p)
        nrms.append(nrm)
        cols.append(_texture(uv, tex, base, alt, size / 2))
        area = {0: 24 * size**2, 1: 4 * math.pi * size**2, 2: 2 * math.pi * size**2 * 2.5}[kind]
        spacing.append(torch.full((n_obj,), math.sqrt(area / n_obj), dtype=torch.float64))

    means = torch.cat(pts)
    normals = torch.cat(nrms)
    rgb = torch.cat(cols).clamp(0, 1)
    sp = torch.cat(spacing)
    n = means.shape[0]
    R = _frame_from_normals(normals, g)
    log_scales = torch.log(torch.stack((0.7 * sp, 0.7 * sp, 0.05 * sp), -1))
    k = SH_REST_SIZES[cfg.sh_degree]
    return GaussianMap(
        means=means.float(),
        quats=rotmat_to_quat(R).float(),
        log_scales=log_scales.float(),
        opacity_logits=torch.full((n, 1), 3.0),
        sh_dc=rgb_to_sh(rgb).float(),
        sh_rest=(torch.randn(n, k, 3, generator=g, dtype=torch.float64) * cfg.view_dependence).float(),
        source=f"synthetic(seed={cfg.seed})",
    )
