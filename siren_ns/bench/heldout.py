"""Quality of a map at real photos that no run trained on: the photos, undistorted, with their cameras in a
run's model frame, and PSNR/SSIM of the map's renders there."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.io.nerfstudio_dataset import frame_pinhole
from siren_ns.render import PinholeCameras, render_map


@dataclass
class HeldoutPhotos:
    """Undistorted photos and their pinhole cameras in the capture's (data) frame."""

    names: list[str]
    images: Tensor
    """[N, H, W, 3] float in [0, 1]."""
    cameras: PinholeCameras
    """OpenCV axes, capture frame."""

    def in_frame(self, T_frame_capture: Sim3) -> PinholeCameras:
        """The cameras carried into another frame (a run's model frame)."""
        c2w = T_frame_capture.apply_to_poses(self.cameras.c2w.double()).to(self.cameras.c2w)
        return PinholeCameras(c2w, self.cameras.K, self.cameras.width, self.cameras.height)


def _undistort(img: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An OpenCV-undistorted image cropped to its valid region, with its new intrinsics (alpha 0: no black
    border), as nerfstudio's full-image datamanager prepares splatfacto's training photos."""
    h, w = img.shape[:2]
    K_new, (x, y, rw, rh) = cv2.getOptimalNewCameraMatrix(K, dist, (w, h), 0)
    out = cv2.undistort(img, K, dist, None, K_new)[y:y + rh, x:x + rw]
    K_new = K_new.copy()
    K_new[0, 2] -= x
    K_new[1, 2] -= y
    return out, K_new


def read_heldout_photos(capture: Path, names: list[str], folder: str) -> HeldoutPhotos:
    """The named photos of a nerfstudio capture (transforms.json with one intrinsics block) from its image
    folder `folder` (images_<n>: intrinsics scaled to the files' size), undistorted by k1, k2, p1, p2."""
    capture = Path(capture)
    meta = json.loads((capture / "transforms.json").read_text(encoding="utf-8"))
    by_name = {Path(f["file_path"]).name: f for f in meta["frames"]}
    dist = np.array([meta.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")], dtype=np.float64)
    images, Ks, c2ws = [], [], []
    for name in names:
        path = capture / folder / name
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"{path}: not a readable image")
        c2w, K, (w, h) = frame_pinhole(by_name[name], meta)
        K = np.diag([bgr.shape[1] / w, bgr.shape[0] / h, 1.0]) @ K.numpy()  # the folder's image size
        und, K_new = _undistort(bgr, K, dist) if np.any(dist) else (bgr, K)
        images.append(torch.from_numpy(und[..., ::-1].copy()).float() / 255.0)
        Ks.append(torch.from_numpy(K_new).float())
        c2ws.append(c2w)
    shapes = {tuple(im.shape) for im in images}
    if len(shapes) != 1:
        raise ValueError(f"{capture / folder}: held-out photos differ in size after undistortion: {sorted(shapes)}")
    h, w = images[0].shape[:2]
    return HeldoutPhotos(list(names), torch.stack(images), PinholeCameras(torch.stack(c2ws).float(), torch.stack(Ks), w, h))


def ssim(a: Tensor, b: Tensor) -> float:
    """SSIM of two [H, W, 3] images in [0, 1] (11-px Gaussian window, σ 1.5: the usual definition)."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    x, y = (t.detach().clamp(0, 1).permute(2, 0, 1)[None].double() for t in (a, b))
    return float(structural_similarity_index_measure(x, y, data_range=1.0))


def map_quality(gmap: GaussianMap, photos: HeldoutPhotos, T_model_capture: Sim3, device: str = "cpu",
                save_dir: Path | None = None) -> dict:
    """PSNR (dB) and SSIM of the map's renders (black background) at the held-out photos, with the cameras
    carried into the map's frame by T_model_capture. -> {psnr, psnr_std, ssim, ssim_std, per_image}; with
    save_dir, also writes <name>.png renders there."""
    from siren_ns.images import psnr, save_png

    cams = photos.in_frame(T_model_capture)
    gmap = gmap.to(device)
    per = []
    for i, name in enumerate(photos.names):
        with torch.no_grad():
            rgb = render_map(gmap, cams[i]).rgb[0].cpu()
        per.append({"name": name, "psnr": psnr(rgb, photos.images[i]), "ssim": ssim(rgb, photos.images[i])})
        if save_dir is not None:
            save_png(Path(save_dir) / Path(name).with_suffix(".png").name, rgb)
    p = np.array([r["psnr"] for r in per])
    s = np.array([r["ssim"] for r in per])
    return {"psnr": float(p.mean()), "psnr_std": float(p.std()), "ssim": float(s.mean()),
            "ssim_std": float(s.std()), "per_image": per}
