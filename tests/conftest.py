from __future__ import annotations

import json
import math

import pytest
import torch

from siren_ns.gaussians import GaussianMap
from siren_ns.render.cameras import orbit_cameras


def random_map(n: int, sh_degree: int = 3, n_features: int = 0, seed: int = 0, spread: float = 0.5, size: float = 0.06) -> GaussianMap:
    g = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2 - 1
    return GaussianMap(
        means=torch.randn(n, 3, generator=g) * spread,
        quats=torch.randn(n, 4, generator=g),
        log_scales=math.log(size) + 0.3 * torch.randn(n, 3, generator=g),
        opacity_logits=torch.randn(n, 1, generator=g),
        sh_dc=torch.randn(n, 3, generator=g) * 0.5,
        sh_rest=torch.randn(n, k, 3, generator=g) * 0.2,
        features=torch.randn(n, n_features, generator=g) if n_features else None,
        source="random",
        encoder="test" if n_features else None,
    )


def wall_map(x0, x1, y0, y1, z, step=0.1) -> GaussianMap:
    """Opaque flat Gaussians tiling the rectangle [x0, x1] × [y0, y1] at depth z."""
    xs, ys = torch.arange(x0, x1 + 1e-9, step), torch.arange(y0, y1 + 1e-9, step)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    means = torch.stack((gx.flatten(), gy.flatten(), torch.full((gx.numel(),), z)), -1).float()
    n = len(means)
    return GaussianMap(
        means=means, quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        log_scales=torch.log(torch.tensor([[step, step, step / 10]])).repeat(n, 1),
        opacity_logits=torch.full((n, 1), 6.0), sh_dc=torch.zeros(n, 3), sh_rest=torch.zeros(n, 0, 3))


@pytest.fixture
def small_cameras():
    return orbit_cameras(torch.zeros(3), 2.5, 3, width=37, height=29, fov_x_deg=50)


def write_cameras_json(path, c2w, width=80, height=60, fx=50.0, fy=55.0):
    """cameras.json as 3DGS writes it: its cameras hold R (camera-to-world rotation, OpenCV axes) and T (the
    world-to-camera translation); the file holds the inverse of [Rᵀ | T] as `rotation` and `position`."""
    entries = []
    for i, pose in enumerate(c2w.double()):
        R, T = pose[:3, :3], -pose[:3, :3].T @ pose[:3, 3]
        Rt = torch.eye(4, dtype=torch.float64)
        Rt[:3, :3], Rt[:3, 3] = R.T, T
        inv = torch.linalg.inv(Rt)
        entries.append({"id": i, "img_name": f"{i:05d}", "width": width, "height": height,
                        "position": inv[:3, 3].tolist(), "rotation": inv[:3, :3].tolist(), "fx": fx, "fy": fy})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(entries))
