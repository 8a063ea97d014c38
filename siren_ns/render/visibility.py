"""Which places a map's own cameras saw: the map's depth rendered at each of its training cameras, then a depth
test of any point against those renders (a visibility map, occlusion included, unlike a frustum test)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.render.cameras import PinholeCameras
from siren_ns.render.rasterize import render_map


@dataclass
class DepthBuffers:
    """A map's depth as its own cameras see it, at a reduced resolution."""

    c2w: Tensor
    """[C, 4, 4] float64 camera-to-world (OpenCV axes), in the map's frame."""
    K: Tensor
    """[C, 3, 3] float64 intrinsics of the buffers (scaled from the cameras')."""
    depth: list[Tensor]
    """C tensors [h_c, w_c]: camera-z depth of the map's surface, +inf where the map draws less than
    `min_alpha` (the camera saw through)."""


def depth_buffers(gmap: GaussianMap, c2w: Tensor, K: Tensor, sizes: Tensor, max_side: int = 240,
                  min_alpha: float = 0.5, device="cpu") -> DepthBuffers:
    """Render `gmap`'s depth at each camera, downscaled so that its longer side is at most `max_side` pixels.

    c2w: [C, 4, 4], K: [C, 3, 3], sizes: [C, 2] (width, height), each camera its own size.
    """
    gmap = gmap.to(device)
    Ks, depths = [], []
    for i in range(len(c2w)):
        w, h = (int(v) for v in sizes[i])
        f = min(1.0, max_side / max(w, h))
        bw, bh = max(1, round(w * f)), max(1, round(h * f))
        Ki = K[i].double().clone()
        Ki[0] *= bw / w
        Ki[1] *= bh / h
        cam = PinholeCameras(c2w[i:i + 1].float(), Ki[None].float(), bw, bh)
        with torch.no_grad():
            out = render_map(gmap, cam.to(device), depth_only=True)
        d = out.depth[0, ..., 0].cpu()
        depths.append(torch.where(out.alpha[0, ..., 0].cpu() >= min_alpha, d, torch.full_like(d, float("inf"))))
        Ks.append(Ki)
    return DepthBuffers(c2w.double().cpu(), torch.stack(Ks) if Ks else torch.zeros(0, 3, 3, dtype=torch.float64),
                        depths)


def project_into(points: Tensor, c2w: Tensor, K: Tensor, width: int, height: int) -> tuple[Tensor, Tensor, Tensor]:
    """points [P, 3] float64 seen by one camera (c2w [4, 4] OpenCV axes, K [3, 3]) -> (pixels [P, 2], camera-z
    depth [P], inside [P]: in front of the camera and within its width × height image)."""
    R, t = c2w[:3, :3].double(), c2w[:3, 3].double()
    local = (points - t) @ R  # Rᵀ (x − t)
    z = local[:, 2]
    uv = (local @ K.double().T)[:, :2] / z.clamp_min(1e-12)[:, None]
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return uv, z, inside


def seen_fraction(points: Tensor, c2w: Tensor, K: Tensor, size: Tensor) -> Tensor:
    """Per camera, the fraction of `points` [P, 3] that project into its image in front of it (a frustum test,
    no occlusion). c2w: [C, 4, 4] OpenCV axes; K: [C, 3, 3]; size: [C, 2] width, height -> [C] float64"""
    x = points.detach().double().cpu()
    return torch.tensor([project_into(x, c2w[c], K[c], *(float(v) for v in size[c]))[2].double().mean()
                         for c in range(len(c2w))], dtype=torch.float64)


def views_seeing(points: Tensor, buffers: DepthBuffers, tolerance: float) -> Tensor:
    """How many of the buffers' cameras saw each point: it projects inside the image, in front of the camera,
    and not behind the map's surface there by more than `tolerance` of that surface's depth.

    points: [P, 3] in the buffers' frame -> [P] int64
    """
    x = points.detach().double().cpu()
    n = torch.zeros(len(x), dtype=torch.long)
    for i, depth in enumerate(buffers.depth):
        h, w = depth.shape
        uv, z, inside = project_into(x, buffers.c2w[i], buffers.K[i], w, h)
        u = uv[:, 0].clamp(0, w - 1).long()
        v = uv[:, 1].clamp(0, h - 1).long()
        n += (inside & (z <= depth.double()[v, u] * (1 + tolerance))).long()
    return n


def seen_most_by_own(points: Tensor, own: DepthBuffers, others: list[tuple[Sim3, DepthBuffers]],
                     tolerance: float) -> tuple[Tensor, Tensor]:
    """Whether one map's cameras saw each point in at least as many views as each other map's cameras did.

    points: [P, 3] in the frame of `own`; others: (T_other_own, that map's buffers in its frame).
    -> (views of `own` seeing each point [P] int64, [P] bool)
    """
    n = views_seeing(points, own, tolerance)
    ok = torch.ones(len(n), dtype=torch.bool)
    x = points.detach().double().cpu()
    for T_other_own, buffers in others:
        ok &= n >= views_seeing(T_other_own.apply(x), buffers, tolerance)
    return n, ok
