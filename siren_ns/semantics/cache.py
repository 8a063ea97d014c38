"""Per-image feature maps, computed once and cached on disk; sampling them at pixel positions.

Layout: `root/<encoder name>/<hash of encoder.settings()>/<image hash>.npy`, float16 [h, w, D]
at the encoder's reduced resolution, each written atomically; `settings.json` beside them says
what produced them. The image hash is the SHA-256 of the file's bytes for a path, of the pixel
values (with shape and dtype) for a tensor, so renamed or copied files still hit the cache.
Loaded maps are float32 and renormalised (float16 storage leaves norms off by ~1e-3).
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from siren_ns.io.atomic import atomic_path, write_text_atomic
from siren_ns.semantics.encoders import Encoder

ImageLike = Union[str, Path, Tensor]
"""An image file, or an image tensor [H, W, 3] float in [0, 1]."""


class ImageReadError(ValueError):
    """An image file could not be read or decoded. str() names the file."""

    def __init__(self, path, problem: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {problem}")


def decode_image(data: bytes, path) -> Tensor:
    """Encoded image bytes (PNG, JPEG, ...) -> [H, W, 3] float32 RGB in [0, 1]; `path` names it in errors."""
    import cv2

    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if arr is None:
        raise ImageReadError(path, "not a readable image (empty, truncated or an unknown format)")
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    elif arr.shape[-1] == 4:
        arr = arr[..., :3]  # alpha dropped: encoders see colour only
    scale = 65535.0 if arr.dtype == np.uint16 else 255.0
    return torch.from_numpy(np.ascontiguousarray(arr[..., ::-1]).astype(np.float32) / scale)


def read_image(path) -> Tensor:
    """Image file -> [H, W, 3] float32 RGB in [0, 1]; a clear error naming the file if unreadable."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ImageReadError(path, f"cannot read the file ({e.strerror or e})") from e
    return decode_image(data, path)


def image_hash(image: ImageLike) -> str:
    """SHA-256 hex of a file's bytes, or of a tensor's dtype, shape and values."""
    h = hashlib.sha256()
    if isinstance(image, Tensor):
        t = image.detach().cpu().contiguous()
        h.update(f"tensor {t.dtype} {tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    else:
        path = Path(image)
        try:
            h.update(path.read_bytes())
        except OSError as e:
            raise ImageReadError(path, f"cannot read the file ({e.strerror or e})") from e
    return h.hexdigest()


class FeatureCache:
    """Feature maps of images under `root`, keyed by image content and encoder settings."""

    def __init__(self, root):
        self.root = Path(root)

    def folder(self, encoder: Encoder) -> Path:
        """Where this encoder's (with these settings) maps live."""
        return self.root / encoder.name / encoder.settings_hash()

    def path(self, image: ImageLike, encoder: Encoder) -> Path:
        """The cache file of one image's map."""
        return self.folder(encoder) / f"{image_hash(image)[:32]}.npy"

    def get(
        self,
        images: Union[Sequence[ImageLike], Tensor],
        encoder: Encoder,
        batch_size: int = 4,
        progress: bool = True,
    ) -> list[Tensor]:
        """Feature maps [h, w, D] (float32, unit norm, CPU) of `images`: a list of paths or [H, W, 3]
        tensors, or a [B, H, W, 3] tensor. Maps not in the cache are computed (consecutive images of
        one size batched by `batch_size`) and stored; a rich progress bar shows when more than one is."""
        if isinstance(images, Tensor):
            if images.ndim != 4:
                raise ValueError(f"a tensor of images must be [B, H, W, 3], got {tuple(images.shape)}")
            images = list(images)
        folder = self.folder(encoder)
        paths = [self.path(im, encoder) for im in images]
        out: list = [self._load(p) for p in paths]
        todo = [i for i, f in enumerate(out) if f is None]
        if not todo:
            return out
        if not (folder / "settings.json").exists():
            write_text_atomic(folder / "settings.json", json.dumps(encoder.settings(), indent=2, sort_keys=True, default=str) + "\n")
        with _progress(len(todo) > 1 and progress, len(todo), f"{encoder.name} features") as advance:
            pending: list[tuple[int, Tensor]] = []

            def flush():
                if not pending:
                    return
                fmaps = encoder.encode(torch.stack([im for _, im in pending]))
                for (i, _), fmap in zip(pending, fmaps):
                    out[i] = self._store(paths[i], fmap)
                advance(len(pending))
                pending.clear()

            for i in todo:
                im = images[i] if isinstance(images[i], Tensor) else read_image(images[i])
                if im.ndim != 3 or im.shape[-1] != 3:
                    raise ValueError(f"image {i} must be [H, W, 3], got {tuple(im.shape)}")
                if pending and (pending[0][1].shape != im.shape or len(pending) >= batch_size):
                    flush()
                pending.append((i, im))
            flush()
        return out

    @staticmethod
    def _store(path: Path, fmap: Tensor) -> Tensor:
        arr = np.ascontiguousarray(fmap.detach().cpu().to(torch.float16).numpy())
        buf = io.BytesIO()
        np.save(buf, arr)
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.getvalue())
        return F.normalize(torch.from_numpy(arr).float(), dim=-1)  # exactly what a later load gives

    @staticmethod
    def _load(path: Path):
        if not path.is_file():
            return None
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError):
            return None  # damaged entry (not ours to trust): recompute and replace it
        if arr.ndim != 3 or arr.dtype != np.float16:
            return None
        return F.normalize(torch.from_numpy(arr).float(), dim=-1)


class _progress:
    """Context manager yielding advance(n); a transient rich bar when `show`, else a no-op."""

    def __init__(self, show: bool, total: int, label: str):
        self.show, self.total, self.label = show, total, label

    def __enter__(self):
        if not self.show:
            return lambda n: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), transient=True)
        self._bar.__enter__()
        task = self._bar.add_task(self.label, total=self.total)
        return lambda n: self._bar.advance(task, n)

    def __exit__(self, *exc):
        if self.show:
            self._bar.__exit__(*exc)
        return False


def _to_grid(pixels: Tensor, image_size: tuple[int, int]) -> Tensor:
    W, H = image_size
    scale = torch.tensor([2.0 / W, 2.0 / H], dtype=torch.float32, device=pixels.device)
    return pixels.float() * scale - 1.0


def sample_features(fmap: Tensor, pixels: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Bilinear samples of a feature map at image positions, renormalised.

    fmap: [h, w, D] covering the whole W x H image; pixels: [P, 2] (x, y) in full-image pixel
    coordinates, the image spanning [0, W] x [0, H], so pixel (i, j)'s centre is (i + 0.5, j + 0.5)
    and feature cell (u, v)'s centre is ((u + 0.5) W / w, (v + 0.5) H / h) (align_corners=False).
    Positions beyond the outermost cell centres take the border value. Returns [P, D].
    """
    h, w, D = fmap.shape
    grid = _to_grid(pixels, image_size).view(1, 1, -1, 2).to(fmap.device)
    src = fmap.permute(2, 0, 1)[None].float()
    out = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return F.normalize(out[0, :, 0].T, dim=-1)


def upsample(fmap: Tensor, H: int, W: int) -> Tensor:
    """fmap: [h, w, D] -> [H, W, D], bilinear (align_corners=False), renormalised per pixel;
    the same values as `sample_features` at every pixel centre."""
    out = F.interpolate(fmap.permute(2, 0, 1)[None].float(), (H, W), mode="bilinear", align_corners=False)
    return F.normalize(out[0].permute(1, 2, 0), dim=-1)
