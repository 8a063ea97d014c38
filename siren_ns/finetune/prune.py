"""Pruning before finetuning: the fused map's Gaussians that no view supervises (none of their blending weight
falls on a masked-in pixel of any view) get no gradient from finetuning and would stay as they are, floaters
included."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.io.atomic import atomic_path
from siren_ns.io.nerfstudio_dataset import frame_pinhole
from siren_ns.io.nerfstudio_run import GAUSS_PREFIX, load_checkpoint, register_safe_globals
from siren_ns.registration.lift import weighted_feature_sums
from siren_ns.render import PinholeCameras


def dataset_views(transforms: Path) -> list[tuple[PinholeCameras, Tensor]]:
    """The cameras (OpenCV axes) and masks [H, W] bool of a dataset written by `write_finetune_dataset`."""
    transforms = Path(transforms)
    meta = json.loads(transforms.read_text(encoding="utf-8"))
    views = []
    for f in meta["frames"]:
        c2w, K, (w, h) = frame_pinhole(f)
        mask = cv2.imread(str(transforms.parent / f["mask_path"]), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise FileNotFoundError(f"{transforms.parent / f['mask_path']}: mask not readable")
        views.append((PinholeCameras(c2w[None].float(), K[None].float(), w, h), torch.from_numpy(mask > 127)))
    return views


def view_support(gmap: GaussianMap, views: list[tuple[PinholeCameras, Tensor]], device="cpu") -> Tensor:
    """[N] every Gaussian's blending weight summed over the masked-in pixels of all views: Σ_v Σ_p w_ip m_v(p)."""
    g = gmap.to(device)
    total = torch.zeros(len(g), dtype=torch.float64, device=device)
    for cams, mask in views:
        cams = cams.to(device)
        m = mask.to(device=device, dtype=g.means.dtype)[..., None]
        _, sums, _ = weighted_feature_sums(g.means, g.quats, g.scales, g.opacities, g.sh, cams.viewmats[0],
                                           cams.K[0], cams.width, cams.height, lambda rgb: m, 1,
                                           sh_degree=g.sh_degree)
        total += sums[:, 0].double()
    return total.cpu()


def prune_checkpoint(src: Path, keep: Tensor, dst: Path) -> int:
    """Write a copy of the nerfstudio checkpoint `src` holding only the Gaussians where `keep` [N] is true
    (every per-Gaussian tensor of the pipeline indexed alike), with no optimizer or scheduler state (theirs is
    per Gaussian too: training restarts its moments, as from a fused run). Atomic. -> Gaussians removed."""
    register_safe_globals()
    ckpt = load_checkpoint(src)
    pipeline = ckpt["pipeline"]
    n = len(keep)
    for k, v in pipeline.items():
        if k.startswith(GAUSS_PREFIX) and isinstance(v, Tensor) and v.dim() >= 1:
            if v.shape[0] != n:
                raise ValueError(f"{src}: {k} has {v.shape[0]} rows, the map {n} Gaussians")
            pipeline[k] = v[keep]
    ckpt.update(optimizers={}, schedulers={}, scalers={})
    with atomic_path(dst) as tmp:
        torch.save(ckpt, tmp)
    return int((~keep).sum())
