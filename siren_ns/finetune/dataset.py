"""One nerfstudio dataset of views rendered from several submaps, every pose in the fused map's frame.

Each view is rendered from its submap alone, in the submap's own frame, and its pose is carried into the
fused frame with the registration's Sim(3) (`Sim3.apply_to_poses`): a scaled frame moves the camera's centre
and turns it, but the camera sees the same image. Per view (name `s<k>_<view>`, k the submap's index):

    images/s1_0007.png   RGBA, straight alpha: the submap's colour where it draws and its accumulated opacity,
                         so that nerfstudio composites it over the model's background as the model renders
    masks/s1_0007.png    nerfstudio's per-image mask: 255 where the submap's alpha ≥ mask_min_alpha (and,
                         given its training cameras, where they saw the pixel's surface point, in at least
                         as many views as any other submap's cameras: `coverage.best_seen_pixels`); only
                         those pixels supervise the fused map (one map's floaters do not overwrite another's
                         good region, and where a submap shows nothing it says nothing)
    depths/s1_0007.npy   float32 [H, W] expected camera-z depth in the fused frame's units (0: nothing drawn)

transforms.json lists them with "mask_path" and "depth_file_path", and a "siren" entry per frame: the submap's
index, the view's index among that submap's planned cameras, and its mask's coverage.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from siren_ns.finetune.coverage import best_seen_pixels
from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.images import save_mask_png, save_png
from siren_ns.io.atomic import atomic_path
from siren_ns.io.nerfstudio_dataset import frame_entry, write_transforms
from siren_ns.render import PinholeCameras, render_map
from siren_ns.render.visibility import DepthBuffers


@dataclass
class SubmapViews:
    """What one submap contributes: the map, its transform into the fused frame, and cameras in its frame."""

    index: int
    """The submap's index in the fused run's record (0: the reference)."""
    gmap: GaussianMap
    """The submap, in its own model frame."""
    T_fused_submap: Sim3
    """The submap's model coordinates -> the fused map's."""
    cameras: PinholeCameras
    """Views to render, camera-to-world in the submap's frame (OpenCV axes)."""
    coverage: Optional[DepthBuffers] = None
    """The submap's depth rendered at its own training cameras (its frame): when given, a pixel supervises only
    where they saw its surface point, and in at least as many views as the cameras of each other submap that
    has them."""


@dataclass
class DatasetSummary:
    transforms: Path
    """The dataset's transforms.json."""
    written: dict = field(default_factory=dict)
    """Submap index -> views written."""
    dropped: dict = field(default_factory=dict)
    """Submap index -> views left out because their mask covered less than `min_coverage` of the image."""

    @property
    def n_views(self) -> int:
        return sum(self.written.values())


def _save_depth(path: Path, depth: torch.Tensor) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, depth.detach().cpu().float().numpy())


def render_view(gmap: GaussianMap, camera: PinholeCameras, device="cpu") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One view of `gmap` over nothing: (rgba [H, W, 4] with straight alpha, alpha [H, W], depth [H, W])."""
    with torch.no_grad():
        out = render_map(gmap, camera.to(device))
    alpha, depth = out.alpha[0, ..., 0].cpu(), out.depth[0, ..., 0].cpu()
    rgb = (out.rgb[0].cpu() / alpha[..., None].clamp_min(1e-6)).clamp(0, 1) * (alpha[..., None] > 0)
    return torch.cat((rgb, alpha[..., None].clamp(0, 1)), -1), alpha, depth


def write_finetune_dataset(
    submaps: list[SubmapViews],
    out_dir,
    mask_min_alpha: float = 0.5,
    min_coverage: float = 0.01,
    coverage_tolerance: float = 0.1,
    device="cpu",
    progress: Optional[Callable[[int, int], None]] = None,
) -> DatasetSummary:
    """Render every submap's cameras from that submap alone and write them as one nerfstudio dataset in
    OUT_DIR, poses in the fused frame. Views whose mask covers less than `min_coverage` of the image are left
    out. coverage_tolerance: how far behind a submap's surface a point still counts as seen by its cameras
    (fraction of the depth). progress(done, total) is called after each view. -> what was written (no
    transforms.json is written, and `transforms` names where it would be, when no view is usable)"""
    out_dir = Path(out_dir)
    for sub in ("images", "masks", "depths"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    total = sum(len(s.cameras) for s in submaps)
    summary = DatasetSummary(out_dir / "transforms.json")
    frames, done = [], 0
    for sub in submaps:
        gmap = sub.gmap.to(device)
        c2w_fused = sub.T_fused_submap.apply_to_poses(sub.cameras.c2w.double())
        others = [(o.T_fused_submap.inverse() @ sub.T_fused_submap, o.coverage) for o in submaps
                  if o is not sub and o.coverage is not None]
        written = dropped = 0
        for j in range(len(sub.cameras)):
            rgba, alpha, depth = render_view(gmap, sub.cameras[j], device)
            mask = alpha >= mask_min_alpha
            if sub.coverage is not None:
                mask &= best_seen_pixels(depth, sub.cameras[j], sub.coverage, others, coverage_tolerance)
            coverage = mask.float().mean().item()
            done += 1
            if coverage < min_coverage:
                dropped += 1
            else:
                name = f"s{sub.index}_{j:04d}"
                save_png(out_dir / "images" / f"{name}.png", rgba)
                save_mask_png(out_dir / "masks" / f"{name}.png", mask)
                _save_depth(out_dir / "depths" / f"{name}.npy", torch.where(alpha > 0, depth * sub.T_fused_submap.s, 0.0))
                frames.append(frame_entry(
                    f"images/{name}.png", c2w_fused[j], sub.cameras.K[j], sub.cameras.width, sub.cameras.height,
                    mask_path=f"masks/{name}.png", depth_file_path=f"depths/{name}.npy",
                    siren={"submap": sub.index, "view": j, "coverage": round(coverage, 4)},
                ))
                written += 1
            if progress is not None:
                progress(done, total)
        summary.written[sub.index], summary.dropped[sub.index] = written, dropped
    if frames:
        write_transforms(out_dir, frames)
    return summary
