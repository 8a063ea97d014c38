"""Seeded synthetic Gaussian-splat scenes: a textured floor and objects made of flat surface Gaussians,
each Gaussian carrying a semantic feature that is consistent per object part.

A scene is a `SceneLayout` (what stands where, what it looks like, what its parts "mean") from which
Gaussians are sampled; two maps of one place are two independent samplings of one layout, as two
robots' trained maps are two independent estimates of one room.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from siren_ns.gaussians import SH_REST_SIZES, GaussianMap
from siren_ns.geometry.quaternions import rotmat_to_quat
from siren_ns.geometry.sh_rotation import rgb_to_sh

N_PARTS = 8
"""Semantic parts per object: the octants of its own frame."""
FEATURE_ENCODER = "synthetic"
"""Encoder name recorded in generated maps' features."""


@dataclass
class SceneConfig:
    """A room-sized scene: a square floor with objects standing on it (z up)."""

    seed: int = 0
    """Seed of every random choice."""
    n_gaussians: int = 20_000
    """Approximate number of Gaussians in the scene."""
    n_objects: int = 8
    """Number of objects on the floor, repeated ones included."""
    n_repeated: int = 0
    """How many of the objects are identical copies (shape, texture, features) of another object, placed
    elsewhere and turned: repeated furniture, which makes raw nearest-neighbour feature matching ambiguous."""
    floor_size: float = 4.0
    """Side of the square floor, metres."""
    sh_degree: int = 3
    """SH degree of the colours; bands above 0 get small random view dependence."""
    view_dependence: float = 0.05
    """Standard deviation of the higher-band SH coefficients."""
    feature_dim: int = 64
    """Width of the per-Gaussian semantic features; 0 for none."""
    feature_noise: float = 0.2
    """Norm of the per-Gaussian feature noise, relative to a unit feature."""
    feature_variation: float = 0.4
    """Norm of the smooth variation of features across each part (a field, not a constant per part)."""


@dataclass
class ObjectSpec:
    """One object standing on the floor."""

    kind: int
    """0 box, 1 sphere, 2 cylinder."""
    size: float
    """Half-size, metres."""
    center: Tensor
    """[3] centre."""
    yaw: float
    """Rotation about z, radians."""
    texture: int
    """Procedural texture: 0 checker, 1 stripes, 2 rings."""
    base: Tensor
    """[3] first texture colour."""
    alt: Tensor
    """[3] second texture colour."""
    identity: int
    """Which appearance and semantics it has: copies share the identity of their original."""


@dataclass
class SceneLayout:
    """Everything a scene is, before Gaussians are sampled from it."""

    cfg: SceneConfig
    objects: list[ObjectSpec]
    part_features: Tensor
    """[n_identities, N_PARTS, D] unit feature of each part of each object identity (D may be 0)."""
    floor_features: Tensor
    """[2, D] features of the floor's two checker colours: two large, non-distinctive regions."""
    variation: list[tuple[Tensor, Tensor, Tensor]]
    """Per object identity (then the floor, last): random Fourier features (W [F, 3], b [F], A [F, D]) of
    the smooth variation Σ_f A_f sin(W_f·x + b_f) over the object's own frame."""


def _frame_from_normals(n: Tensor, g: torch.Generator) -> Tensor:
    """Rotation matrices whose third column is the unit normal, random spin about it. n: [N, 3] -> [N, 3, 3]"""
    a = torch.randn(n.shape, generator=g, dtype=n.dtype)
    t1 = torch.nn.functional.normalize(a - (a * n).sum(-1, keepdim=True) * n, dim=-1)
    t2 = torch.linalg.cross(n, t1, dim=-1)
    return torch.stack((t1, t2, n), dim=-1)


def _texture_mask(uv: Tensor, kind: int, period: float) -> Tensor:
    """Which of the two texture colours each surface point has, in [0, 1]. uv: [N, 2] -> [N, 1]"""
    if kind == 0:  # checker
        return ((torch.floor(uv[:, 0] / period) + torch.floor(uv[:, 1] / period)) % 2)[:, None]
    if kind == 1:  # stripes
        return (torch.sin(2 * math.pi * uv[:, 0] / period)[:, None] > 0).to(uv.dtype)
    return (0.5 + 0.5 * torch.cos(2 * math.pi * uv.norm(dim=-1) / period))[:, None]  # smooth rings


def _sample_object(kind: int, n: int, size: float, g: torch.Generator):
    """Points, normals and surface coordinates on a box (0), sphere (1) or cylinder (2), in the object's frame."""
    f64 = torch.float64
    if kind == 1:
        d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=f64), dim=-1)
        uv = torch.stack((torch.atan2(d[:, 1], d[:, 0]) * size, torch.acos(d[:, 2].clamp(-1, 1)) * size), -1)
        return size * d, d, uv
    if kind == 2:
        side = torch.rand(n, generator=g, dtype=f64) < 0.8
        th = torch.rand(n, generator=g, dtype=f64) * 2 * math.pi
        h = torch.rand(n, generator=g, dtype=f64) * 2 * size - size
        rr = size * torch.sqrt(torch.rand(n, generator=g, dtype=f64))
        radial = torch.stack((torch.cos(th), torch.sin(th), torch.zeros_like(th)), -1)
        top = torch.tensor([0.0, 0.0, 1.0], dtype=f64).expand(n, 3)
        p = torch.where(side[:, None], size * radial + h[:, None] * top, rr[:, None] * radial + size * top)
        nrm = torch.where(side[:, None], radial, top)
        uv = torch.where(side[:, None], torch.stack((th * size, h), -1), p[:, :2])
        return p, nrm, uv
    face = torch.randint(0, 6, (n,), generator=g)  # box: pick a face, then a point on it
    axis, sign = face // 2, (face % 2) * 2 - 1
    p = (torch.rand(n, 3, generator=g, dtype=f64) * 2 - 1) * size
    p[torch.arange(n), axis] = sign.to(f64) * size
    nrm = torch.zeros(n, 3, dtype=f64)
    nrm[torch.arange(n), axis] = sign.to(f64)
    uv = torch.stack((p[torch.arange(n), (axis + 1) % 3], p[torch.arange(n), (axis + 2) % 3]), -1)
    return p, nrm, uv


def _object_area(kind: int, size: float) -> float:
    return {0: 24 * size**2, 1: 4 * math.pi * size**2, 2: 2 * math.pi * size**2 * 2.5}[kind]


def _rot_z(yaw: float) -> Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def make_layout(cfg: SceneConfig = SceneConfig()) -> SceneLayout:
    """Seeded placement, appearance and semantics of the floor and the objects."""
    if not 0 <= cfg.n_repeated < max(cfg.n_objects, 1):
        raise ValueError(f"n_repeated must be in [0, n_objects), got {cfg.n_repeated} of {cfg.n_objects}")
    g = torch.Generator().manual_seed(cfg.seed)
    half = cfg.floor_size / 2
    n_unique = cfg.n_objects - cfg.n_repeated
    objects: list[ObjectSpec] = []
    for k in range(cfg.n_objects):
        kind = int(torch.randint(0, 3, (1,), generator=g))
        size = 0.15 + 0.25 * float(torch.rand(1, generator=g))
        c_xy = (torch.rand(2, generator=g, dtype=torch.float64) * 2 - 1) * (half - 0.5)
        yaw = 2 * math.pi * float(torch.rand(1, generator=g))
        base, alt = torch.rand(3, generator=g, dtype=torch.float64), torch.rand(3, generator=g, dtype=torch.float64)
        tex = int(torch.randint(0, 3, (1,), generator=g))
        if k >= n_unique:  # a copy: same everything but where it stands and how it is turned
            o = objects[(k - n_unique) % n_unique]
            kind, size, tex, base, alt, ident = o.kind, o.size, o.texture, o.base, o.alt, o.identity
        else:
            ident = k
        center = torch.cat((c_xy, torch.tensor([size], dtype=torch.float64)))
        objects.append(ObjectSpec(kind, size, center, yaw, tex, base, alt, ident))
    d = cfg.feature_dim
    part_features = torch.nn.functional.normalize(
        torch.randn(n_unique, 1, d, generator=g, dtype=torch.float64)
        + 0.6 * torch.randn(n_unique, N_PARTS, d, generator=g, dtype=torch.float64), dim=-1) if d else \
        torch.zeros(n_unique, N_PARTS, 0, dtype=torch.float64)
    floor_common = torch.randn(1, d, generator=g, dtype=torch.float64)
    floor_features = torch.nn.functional.normalize(
        floor_common + 0.3 * torch.randn(2, d, generator=g, dtype=torch.float64), dim=-1) if d else \
        torch.zeros(2, 0, dtype=torch.float64)
    variation = []
    for size in [next(o.size for o in objects if o.identity == i) for i in range(n_unique)] + [cfg.floor_size / 4]:
        F = 8
        W = torch.randn(F, 3, generator=g, dtype=torch.float64) * (1.5 / size)
        b = torch.rand(F, generator=g, dtype=torch.float64) * 2 * math.pi
        A = torch.randn(F, d, generator=g, dtype=torch.float64) * (cfg.feature_variation * math.sqrt(2.0 / (F * max(d, 1))))
        variation.append((W, b, A))
    return SceneLayout(cfg, objects, part_features, floor_features, variation)


def _variation(x: Tensor, fourier: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """x: [N, 3] -> [N, D]"""
    W, b, A = fourier
    return torch.sin(x @ W.T + b) @ A


def sample_surfaces(layout: SceneLayout, n_gaussians: int, g: torch.Generator):
    """Surface samples of a layout: points [N, 3], normals [N, 3], rgb [N, 3], spacing [N] (mean distance to
    neighbouring samples), noise-free features [N, D] (float64)."""
    cfg = layout.cfg
    half = cfg.floor_size / 2
    n_floor = n_gaussians // 3
    n_obj = (n_gaussians - n_floor) // max(cfg.n_objects, 1)
    f64 = torch.float64
    xy = (torch.rand(n_floor, 2, generator=g, dtype=f64) * 2 - 1) * half
    floor_mask = _texture_mask(xy, 0, cfg.floor_size / 8)
    pts = [torch.cat((xy, torch.zeros(n_floor, 1, dtype=f64)), -1)]
    nrms = [torch.tensor([0.0, 0.0, 1.0], dtype=f64).expand(n_floor, 3)]
    floor_a, floor_b = torch.tensor([0.55, 0.5, 0.45], dtype=f64), torch.tensor([0.3, 0.28, 0.25], dtype=f64)
    cols = [floor_a * (1 - floor_mask) + floor_b * floor_mask]
    spacing = [torch.full((n_floor,), cfg.floor_size / math.sqrt(n_floor), dtype=f64)]
    floor_var = _variation(pts[0], layout.variation[-1]) * 0.5
    feats = [layout.floor_features[floor_mask.squeeze(-1).round().long()] + floor_var]
    for o in layout.objects:
        p, nrm, uv = _sample_object(o.kind, n_obj, o.size, g)
        part = (p[:, 0] > 0).long() + 2 * (p[:, 1] > 0).long() + 4 * (p[:, 2] > 0).long()
        R = _rot_z(o.yaw)
        pts.append(p @ R.T + o.center)
        nrms.append(nrm @ R.T)
        m = _texture_mask(uv, o.texture, o.size / 2)
        cols.append(o.base * (1 - m) + o.alt * m)
        spacing.append(torch.full((n_obj,), math.sqrt(_object_area(o.kind, o.size) / n_obj), dtype=f64))
        feats.append(layout.part_features[o.identity][part] + _variation(p, layout.variation[o.identity]))
    return torch.cat(pts), torch.cat(nrms), torch.cat(cols).clamp(0, 1), torch.cat(spacing), torch.cat(feats)


def gaussians_from_surfaces(points: Tensor, normals: Tensor, rgb: Tensor, spacing: Tensor, features: Tensor,
                            cfg: SceneConfig, g: torch.Generator, source: str) -> GaussianMap:
    """Flat Gaussians (a disc of radius ~spacing, thin along the normal) at surface samples; features get noise."""
    n = points.shape[0]
    R = _frame_from_normals(normals, g)
    log_scales = torch.log(torch.stack((0.7 * spacing, 0.7 * spacing, 0.05 * spacing), -1))
    k = SH_REST_SIZES[cfg.sh_degree]
    feats = None
    if features.shape[1]:
        sigma = cfg.feature_noise / math.sqrt(features.shape[1])
        feats = features + sigma * torch.randn(features.shape, generator=g, dtype=features.dtype)
    return GaussianMap(
        means=points.float(),
        quats=rotmat_to_quat(R).float(),
        log_scales=log_scales.float(),
        opacity_logits=torch.full((n, 1), 3.0),
        sh_dc=rgb_to_sh(rgb).float(),
        sh_rest=(torch.randn(n, k, 3, generator=g, dtype=torch.float64) * cfg.view_dependence).float(),
        features=feats,
        source=source,
        encoder=FEATURE_ENCODER if feats is not None else None,
    )


def make_scene(cfg: SceneConfig = SceneConfig()) -> GaussianMap:
    """A seeded scene of flat, textured surface Gaussians with per-part features (float32, CPU)."""
    layout = make_layout(cfg)
    g = torch.Generator().manual_seed(cfg.seed + 1_000_003)
    return gaussians_from_surfaces(*sample_surfaces(layout, cfg.n_gaussians, g), cfg, g, f"synthetic(seed={cfg.seed})")


def with_background_shell(gmap: GaussianMap, n: int, radius_factor: float = 4.0, seed: int = 0) -> GaussianMap:
    """`gmap` and `n` large opaque Gaussians on a sphere `radius_factor` times its robust extent from its centre
    (what splatfacto's random initialisation leaves around a scene)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = gmap.robust_box()
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    means = ((lo + hi) / 2 + radius_factor * (hi - lo).norm() * d).float()
    big = gmap.log_scales.amax() + math.log(4.0)
    shell = replace(
        gmap.select(torch.zeros(n, dtype=torch.long)), means=means,
        log_scales=torch.full((n, 3), float(big)), quats=torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4).clone(),
        opacity_logits=torch.full((n, 1), 2.0))
    return GaussianMap.concat([gmap, shell])
