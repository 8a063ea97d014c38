"""Writing nerfstudio-format datasets (transforms.json + images) of views rendered from a map."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sh_rotation import sh_to_rgb
from siren_ns.images import save_png
from siren_ns.io.atomic import atomic_path, write_text_atomic
from siren_ns.render import PinholeCameras, render_map
from siren_ns.render.cameras import OPENCV_TO_OPENGL



def write_point_cloud_ply(path, points: torch.Tensor, rgb: torch.Tensor) -> None:
    """Coloured points as a binary PLY (x y z float, red green blue uchar), as nerfstudio's
    `ply_file_path` seed points. points: [N, 3]; rgb: [N, 3] in [0, 1]."""
    n = points.shape[0]
    arr = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    p = points.detach().cpu().float().numpy()
    c = (rgb.detach().cpu().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    for i, k in enumerate("xyz"):
        arr[k] = p[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        arr[k] = c[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with atomic_path(path) as tmp:
        tmp.write_bytes(header.encode() + arr.tobytes())


def write_rendered_dataset(
    gmap: GaussianMap,
    cameras: PinholeCameras,
    out_dir,
    n_seed_points: int = 0,
    background: Optional[torch.Tensor] = None,
    seed: int = 0,
) -> Path:
    """Render `gmap` into `cameras` and write a nerfstudio dataset: images/frame_*.png and
    transforms.json (PINHOLE, OpenGL camera axes as nerfstudio expects). With n_seed_points > 0,
    also sparse_pc.ply: that many Gaussian centres with their colours, as SfM seed points.

    -> path of transforms.json
    """
    out_dir = Path(out_dir)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    bg = None if background is None else background.expand(len(cameras), 3)
    frames = []
    for i in range(len(cameras)):
        cam = cameras[i]
        with torch.no_grad():
            rgb = render_map(gmap, cam, backgrounds=None if bg is None else bg[i : i + 1]).rgb[0]
        name = f"images/frame_{i:05d}.png"
        save_png(out_dir / name, rgb)
        frames.append(frame_entry(name, cam.c2w[0], cam.K[0], cameras.width, cameras.height))
    ply = None
    if n_seed_points > 0:
        g = torch.Generator().manual_seed(seed)
        idx = torch.randperm(len(gmap), generator=g)[: min(n_seed_points, len(gmap))]
        sub = gmap.select(idx)
        write_point_cloud_ply(out_dir / "sparse_pc.ply", sub.means, sh_to_rgb(sub.sh_dc))
        ply = "sparse_pc.ply"
    return write_transforms(out_dir, frames, ply)


def frame_entry(file_path: str, c2w: torch.Tensor, K: torch.Tensor, width: int, height: int, **extra) -> dict:
    """One frame of a nerfstudio transforms.json: image `file_path` (relative to the dataset folder) seen by a
    pinhole camera. c2w: [4, 4] camera-to-world, OpenCV axes (written in OpenGL axes, as nerfstudio expects);
    K: [3, 3] intrinsics in pixels. `extra` keys are added as they are (e.g. "mask_path")."""
    K = K.detach().cpu().double()
    return {
        "file_path": file_path,
        "transform_matrix": (c2w.detach().cpu().double() @ OPENCV_TO_OPENGL).tolist(),
        "fl_x": K[0, 0].item(), "fl_y": K[1, 1].item(), "cx": K[0, 2].item(), "cy": K[1, 2].item(),
        "w": int(width), "h": int(height), **extra,
    }


def frame_pinhole(frame: dict, meta: Optional[dict] = None) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
    """The inverse of `frame_entry`: a transforms.json frame's (c2w [4, 4] float64, OpenCV axes; K [3, 3] float64;
    (width, height)), its intrinsics its own or, where it has none, the file's shared ones in `meta`."""
    get = lambda k: frame[k] if k in frame else (meta or {})[k]  # noqa: E731
    c2w = torch.tensor(frame["transform_matrix"], dtype=torch.float64) @ OPENCV_TO_OPENGL
    K = torch.tensor([[get("fl_x"), 0, get("cx")], [0, get("fl_y"), get("cy")], [0, 0, 1]], dtype=torch.float64)
    return c2w, K, (int(get("w")), int(get("h")))


def write_transforms(out_dir, frames: list, ply_file_path: Optional[str] = None) -> Path:
    """Write OUT_DIR/transforms.json (PINHOLE cameras) listing `frames` (`frame_entry` dicts), atomically.
    -> its path"""
    meta = {"camera_model": "PINHOLE", "frames": frames}
    if ply_file_path is not None:
        meta["ply_file_path"] = ply_file_path
    path = Path(out_dir) / "transforms.json"
    write_text_atomic(path, json.dumps(meta, indent=2))
    return path
