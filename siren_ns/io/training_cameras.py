"""A map's training cameras in the map's frame: a nerfstudio run's, from its dataset's transforms.json moved into
the run's model frame, or a 3DGS output folder's cameras.json (the reference trainer's layout, which SuperSplat
reads too)."""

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
from siren_ns.geometry.sim3 import Sim3


@dataclass
class TrainingCameras:
    """A map's training cameras in the map's frame (each its own size)."""

    c2w: Tensor
    """[C, 4, 4] camera-to-world, OpenCV axes."""
    K: Tensor
    """[C, 3, 3]"""
    size: Tensor
    """[C, 2] width, height in pixels."""

    def __len__(self) -> int:
        return len(self.c2w)

    def moved(self, T: Sim3) -> "TrainingCameras":
        """The same cameras in another frame (T maps this frame into it)."""
        return TrainingCameras(T.apply_to_poses(self.c2w.double()), self.K, self.size)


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


def cameras_json_beside(map_file: Path) -> Optional[Path]:
    """The cameras.json that belongs to a map file: in the same folder, or, for 3DGS's
    OUTPUT/point_cloud/iteration_N/point_cloud.ply, OUTPUT/cameras.json. None when there is none."""
    map_file = Path(map_file)
    folders = [map_file.parent]
    if map_file.parent.parent.name == "point_cloud":
        folders.append(map_file.parent.parent.parent)
    return next((f / "cameras.json" for f in folders if (f / "cameras.json").is_file()), None)


def read_cameras_json(path: Path) -> TrainingCameras:
    """3DGS's cameras.json: a list of {width, height, position (the camera centre), rotation (3×3
    camera-to-world, OpenCV axes), fx, fy}, principal point at the image centre, in the map's own frame.
    Raises ValueError naming the file and the entry."""
    path = Path(path)
    try:
        entries = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: expected a non-empty list of cameras")
    c2w, K, size = [], [], []
    for i, e in enumerate(entries):
        try:
            R = torch.tensor(e["rotation"], dtype=torch.float64)
            c = torch.tensor(e["position"], dtype=torch.float64)
            w, h, fx, fy = (float(e[k]) for k in ("width", "height", "fx", "fy"))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: camera {i} lacks a numeric width, height, fx, fy, position or rotation "
                             f"({type(err).__name__}: {err})") from None
        ok = R.shape == (3, 3) and c.shape == (3,) and bool(torch.isfinite(R).all() and torch.isfinite(c).all())
        if not ok or min(w, h, fx, fy) <= 0 or not (R @ R.T - torch.eye(3, dtype=R.dtype)).abs().max() < 1e-3:
            raise ValueError(f"{path}: camera {i} needs a 3×3 rotation, a 3-vector position and positive width, "
                             "height, fx, fy")
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3], T[:3, 3] = R, c
        c2w.append(T)
        K.append(torch.tensor([[fx, 0, w / 2], [0, fy, h / 2], [0, 0, 1]], dtype=torch.float64))
        size.append((w, h))
    return TrainingCameras(torch.stack(c2w), torch.stack(K), torch.tensor(size, dtype=torch.float64))


def map_training_cameras(path) -> tuple[Optional[TrainingCameras], str]:
    """The training cameras of a map: a run's (its config.yml or folder) or those of the cameras.json beside a
    map file, with a few words on why there are none (a map file without cameras.json, a dataset moved or
    rewritten since training, an unreadable file)."""
    path = Path(path)
    config = path / "config.yml" if path.is_dir() else path
    if config.suffix.lower() not in (".yml", ".yaml"):
        cams_file = cameras_json_beside(path)
        if cams_file is None:
            return None, "not a nerfstudio run, and no cameras.json beside it"
        try:
            return read_cameras_json(cams_file), ""
        except ValueError as e:
            return None, f"its cameras are unreadable ({e})"
    try:
        cams = training_cameras(config)
    except (OSError, ValueError, KeyError, TypeError) as e:
        return None, f"its dataset's cameras are unreadable ({type(e).__name__}: {e})"
    return (cams, "") if cams is not None else (None, "its dataset was not found")
