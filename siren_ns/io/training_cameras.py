"""A nerfstudio run's training cameras, read from its dataset's transforms.json into the run's model frame."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
from torch import Tensor

from siren_ns.io.nerfstudio_dataset import frame_pinhole
from siren_ns.io.nerfstudio_run import read_run_config
from siren_ns.geometry.frames import model_from_data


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


def map_training_cameras(path) -> tuple[Optional[TrainingCameras], str]:
    """The training cameras of a map given as a run (its config.yml or folder), with a few words on why there
    are none (a .ply or .splat, a dataset moved or rewritten since training)."""
    path = Path(path)
    config = path / "config.yml" if path.is_dir() else path
    if config.suffix.lower() not in (".yml", ".yaml"):
        return None, "not a nerfstudio run"
    try:
        cams = training_cameras(config)
    except (OSError, ValueError, KeyError, TypeError) as e:
        return None, f"its dataset's cameras are unreadable ({type(e).__name__}: {e})"
    return (cams, "") if cams is not None else (None, "its dataset was not found")
