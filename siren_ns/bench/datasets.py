"""Training datasets rendered from synthetic scenes (nerfstudio format, known geometry)."""

from __future__ import annotations

from pathlib import Path

import torch

from siren_ns.bench.synthetic import SceneConfig, make_scene
from siren_ns.io.nerfstudio_dataset import write_rendered_dataset
from siren_ns.render.cameras import PinholeCameras, intrinsics, look_at


def ring_cameras(center: torch.Tensor, radius: float, n: int, width: int, height: int, fov_x_deg: float = 60.0,
                 elevations_deg=(20.0, 40.0), seed: int = 0) -> PinholeCameras:
    """n cameras on rings around `center` (z up) at alternating elevations, looking at it with jitter."""
    g = torch.Generator().manual_seed(seed)
    az = torch.linspace(0, 2 * torch.pi, n + 1, dtype=torch.float64)[:-1] + 0.1 * torch.rand(n, generator=g, dtype=torch.float64)
    el = torch.deg2rad(torch.tensor([elevations_deg[i % len(elevations_deg)] for i in range(n)], dtype=torch.float64))
    eye = center + radius * torch.stack((torch.cos(az) * torch.cos(el), torch.sin(az) * torch.cos(el), torch.sin(el)), -1)
    target = center + 0.2 * radius * (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5)
    c2w = look_at(eye, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).float()
    return PinholeCameras(c2w, intrinsics(fov_x_deg, width, height).expand(n, 3, 3).clone(), width, height)


def make_synthetic_dataset(out_dir, scene: SceneConfig = SceneConfig(), n_views: int = 24, width: int = 96,
                           height: int = 72, n_seed_points: int = 2000) -> Path:
    """Render a synthetic scene from a ring of cameras into a nerfstudio dataset. -> transforms.json"""
    gmap = make_scene(scene)
    lo, hi = gmap.robust_box()
    center = (lo + hi) / 2
    center[2] = 0.3
    cams = ring_cameras(center, 0.7 * (hi - lo).norm().item(), n_views, width, height, seed=scene.seed)
    return write_rendered_dataset(gmap, cams, out_dir, n_seed_points=n_seed_points, seed=scene.seed)
