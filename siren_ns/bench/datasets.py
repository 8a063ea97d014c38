"""Training datasets rendered from synthetic scenes (nerfstudio format, known geometry)."""

from __future__ import annotations

from pathlib import Path

import torch

from siren_ns.bench.synthetic import SceneConfig, make_scene
from siren_ns.io.nerfstudio_dataset import write_rendered_dataset
from siren_ns.render.cameras import ring_cameras


def make_synthetic_dataset(out_dir, scene: SceneConfig = SceneConfig(), n_views: int = 24, width: int = 96,
                           height: int = 72, n_seed_points: int = 2000) -> Path:
    """Render a synthetic scene from a ring of cameras into a nerfstudio dataset. -> transforms.json"""
    gmap = make_scene(scene)
    lo, hi = gmap.robust_box()
    center = (lo + hi) / 2
    center[2] = 0.3
    cams = ring_cameras(center, 0.7 * (hi - lo).norm().item(), n_views, width, height, seed=scene.seed)
    return write_rendered_dataset(gmap, cams, out_dir, n_seed_points=n_seed_points, seed=scene.seed)
