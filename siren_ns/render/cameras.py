"""Pinhole cameras in OpenCV axes (x right, y down, z forward), camera-to-world."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


OPENCV_TO_OPENGL = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
"""Right-multiplying a camera-to-world pose converts between OpenCV and OpenGL camera axes (its own inverse)."""


@dataclass
class PinholeCameras:
    """A batch of C pinhole cameras sharing one image size."""

    c2w: Tensor
    """[C, 4, 4] camera-to-world, OpenCV axes."""
    K: Tensor
    """[C, 3, 3] intrinsics in pixels (principal point in pixel units, pixel centres at +0.5)."""
    width: int
    height: int

    def __len__(self) -> int:
        return self.c2w.shape[0]

    @property
    def viewmats(self) -> Tensor:
        """[C, 4, 4] world-to-camera."""
        return torch.linalg.inv(self.c2w)

    def to(self, device) -> "PinholeCameras":
        return PinholeCameras(self.c2w.to(device), self.K.to(device), self.width, self.height)

    def __getitem__(self, i) -> "PinholeCameras":
        idx = torch.as_tensor([i]) if isinstance(i, int) else i
        return PinholeCameras(self.c2w[idx], self.K[idx], self.width, self.height)


def intrinsics(fov_x_deg: float, width: int, height: int, dtype=torch.float32) -> Tensor:
    """[3, 3] intrinsics with square pixels, horizontal field of view `fov_x_deg`, centred."""
    f = 0.5 * width / torch.tan(torch.deg2rad(torch.tensor(fov_x_deg / 2, dtype=torch.float64)))
    return torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)


def look_at(eye: Tensor, target: Tensor, up: Tensor) -> Tensor:
    """Camera-to-world poses (OpenCV axes) looking from `eye` at `target`.

    eye, target: [C, 3]; up: [3] or [C, 3] (world up; the image's y axis points against it) -> [C, 4, 4]
    """
    z = torch.nn.functional.normalize(target - eye, dim=-1)
    up = up.expand_as(z)
    x = torch.nn.functional.normalize(torch.linalg.cross(z, up, dim=-1), dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    c2w = torch.eye(4, dtype=eye.dtype).repeat(eye.shape[0], 1, 1)
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = x, y, z, eye
    return c2w


def cameras_around(lo: Tensor, hi: Tensor, n: int, width: int, height: int, fov_x_deg: float = 60.0, seed: int = 0):
    """Views of a box (a map's robust box, z up) from rings around it, looking inwards."""
    center = ((lo + hi) / 2).to(torch.float64)
    return ring_cameras(center, 0.7 * (hi - lo).norm().item(), n, width, height, fov_x_deg=fov_x_deg, seed=seed)


def orbit_cameras(
    center: Tensor, radius: float, n: int, width: int, height: int, fov_x_deg: float = 60.0, elevation_deg: float = 25.0
) -> PinholeCameras:
    """n cameras on a circle around `center` (z up), looking at it."""
    az = torch.linspace(0, 2 * torch.pi, n + 1, dtype=torch.float64)[:-1]
    el = torch.deg2rad(torch.tensor(elevation_deg, dtype=torch.float64))
    offs = torch.stack((torch.cos(az) * torch.cos(el), torch.sin(az) * torch.cos(el), torch.sin(el).expand(n)), -1)
    c = center.to(torch.float64)
    eye = c + radius * offs
    c2w = look_at(eye, c.expand_as(eye), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).float()
    return PinholeCameras(c2w, intrinsics(fov_x_deg, width, height).expand(n, 3, 3).clone(), width, height)


def ring_cameras(center: torch.Tensor, radius: float, n: int, width: int, height: int, fov_x_deg: float = 60.0,
                 elevations_deg=(20.0, 40.0), seed: int = 0) -> PinholeCameras:
    """n cameras on rings around `center` (z up) at alternating elevations, looking at it with jitter."""
    g = torch.Generator().manual_seed(seed)
    az = torch.linspace(0, 2 * torch.pi, n + 1, dtype=torch.float64)[:-1] + 0.1 * torch.rand(n, generator=g, dtype=torch.float64)
    el = torch.deg2rad(torch.tensor([elevations_deg[i % len(elevations_deg)] for i in range(n)], dtype=torch.float64))
    eye = center + radius * torch.stack((torch.cos(az) * torch.cos(el), torch.sin(az) * torch.cos(el), torch.sin(el)), -1)
    target = center + 0.2 * radius * (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5)
    c2w = look_at(eye, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).float()
    return PinholeCameras(c2w, intrinsics(fov_x_deg, width, height).expand(n, 3, 3).clone(), width, height)


def surface_points(depth: Tensor, cams: PinholeCameras) -> Tensor:
    """World points of every pixel's surface: camera-z `depth` [C, H, W] of renders from `cams` (pixel centres
    at +0.5) -> [C, H, W, 3] float64."""
    H, W = depth.shape[1:]
    dev = depth.device
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64, device=dev) + 0.5,
                          torch.arange(W, dtype=torch.float64, device=dev) + 0.5, indexing="ij")
    pix = torch.stack((u, v, torch.ones_like(u)), -1)  # [H, W, 3]
    K, c2w = cams.K.to(dev).double(), cams.c2w.to(dev).double()
    rays = torch.einsum("cij,hwj->chwi", torch.linalg.inv(K), pix)
    X = torch.einsum("cij,chwj->chwi", c2w[:, :3, :3], rays * depth.double()[..., None])
    return X + c2w[:, None, None, :3, 3]
