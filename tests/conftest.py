from __future__ import annotations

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


@pytest.fixture
def small_cameras():
    return orbit_cameras(torch.zeros(3), 2.5, 3, width=37, height=29, fov_x_deg=50)
