"""Saving rendered images (atomically) and simple image metrics."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from siren_ns.io.atomic import write_bytes_atomic


def to_uint8(img: Tensor) -> np.ndarray:
    """[H, W, 3] float in [0, 1] -> uint8 RGB array."""
    return (img.detach().clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def save_png(path, img: Tensor) -> None:
    """Write an [H, W, 3] RGB (or [H, W, 4] RGBA, straight alpha) float image as PNG, atomically."""
    import cv2

    arr = to_uint8(img)
    arr = arr[..., ::-1] if arr.shape[-1] == 3 else arr[..., [2, 1, 0, 3]]  # OpenCV's BGR(A)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    write_bytes_atomic(path, buf.tobytes())


def save_mask_png(path, mask: Tensor) -> None:
    """Write an [H, W] boolean mask as a one-channel PNG (255 where true), atomically: nerfstudio's
    per-image "mask_path" format."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(mask.detach().cpu().numpy().astype(np.uint8) * 255))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    write_bytes_atomic(path, buf.tobytes())


def psnr(a: Tensor, b: Tensor) -> float:
    """PSNR in dB of images in [0, 1] (inf when identical)."""
    mse = (a.detach().clamp(0, 1) - b.detach().clamp(0, 1)).pow(2).mean().item()
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)
