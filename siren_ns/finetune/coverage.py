"""Where a submap is reliable beyond its own opacity: the space its robot's training cameras saw. A view
rendered from a submap supervises the fused map only at pixels whose surface point lies inside at least one
of that submap's training cameras' views (occlusion not tested: a frustum, not a visibility map)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
from torch import Tensor

from siren_ns.io.nerfstudio_dataset import frame_pinhole
from siren_ns.io.nerfstudio_run import read_run_config
from siren_ns.registration.frames import model_from_data
from siren_ns.render import PinholeCameras
from siren_ns.render.cameras import surface_points


@dataclass
class TrainingCameras:
    """A run's training cameras in its model frame (each its own size)."""

    c2w: Tensor
    """[C, 4, 4] camera-to-world, OpenCV axes."""
    K: Tensor
    """[C, 3, 3]"""
    size: Tensor
    """[C, 2] width, height in pixels."""


def run_data_path(config: Path, data: str) -> Optional[Path]:
    """A run's dataset folder as its config.yml names it: absolute, relative to where training ran (tried as
    the current folder, then each folder above the run's), or None when not found."""
    p = Path(data)
    if p.is_absolute():
        return p if p.exists() else None
    for base in (Path.cwd(), *Path(config).resolve().parents):
        if (base / p).exists():
            return base / p
    return None


def training_cameras(config: Path) -> Optional[TrainingCameras]:
    """The training cameras of a nerfstudio run from its dataset's transforms.json, moved into the run's model
    frame by its dataparser transform; None when the dataset or the transform is not found."""
    config = Path(config)
    dp_path = config.parent / "dataparser_transforms.json"
    cfg = read_run_config(config)
    data = run_data_path(config, str(cfg.get("data") or cfg["pipeline"]["datamanager"].get("data") or ""))
    if data is None or not dp_path.is_file():
        return None
    transforms = data / "transforms.json" if data.is_dir() else data
    if not transforms.is_file():
        return None
    meta = json.loads(transforms.read_text(encoding="utf-8"))
    T_model_data = model_from_data(json.loads(dp_path.read_text(encoding="utf-8")))
    c2w, K, size = zip(*(frame_pinhole(f, meta) for f in meta["frames"]))
    return TrainingCameras(T_model_data.apply_to_poses(torch.stack(c2w)), torch.stack(K),
                           torch.tensor(size, dtype=torch.float64))


def seen_by(points: Tensor, cams: TrainingCameras) -> Tensor:
    """[P] bool: the point [P, 3] lies in front of at least one camera and projects inside its image."""
    x = points.double()
    R, t = cams.c2w[:, :3, :3], cams.c2w[:, :3, 3]
    local = torch.einsum("cji,cpj->cpi", R, x[None] - t[:, None])  # Rᵀ (x − t), [C, P, 3]
    z = local[..., 2]
    uv = torch.einsum("cij,cpj->cpi", cams.K, local)[..., :2] / z.clamp_min(1e-9)[..., None]
    inside = (z > 0) & (uv >= 0).all(-1) & (uv < cams.size[:, None]).all(-1)
    return inside.any(0)


def covered_pixels(depth: Tensor, camera: PinholeCameras, cams: TrainingCameras) -> Tensor:
    """[H, W] bool: pixels of a one-camera render whose surface point (camera-z `depth` [H, W]) the training
    cameras saw."""
    X = surface_points(depth.cpu()[None], camera)[0]
    return seen_by(X.reshape(-1, 3), cams).reshape(depth.shape)
