"""Where a submap is reliable beyond its own opacity: the places its robot's training cameras saw, and saw at
least as often as any other robot's did. A view rendered from a submap supervises the fused map only at
pixels whose surface point passes that test (the fusion's coverage rule, `fuse.best_seen`, per pixel), so
that where the fusion kept one map's Gaussians, the other map's views do not pull them towards its own."""

from __future__ import annotations

from torch import Tensor

from siren_ns.geometry.sim3 import Sim3
from siren_ns.render import PinholeCameras
from siren_ns.render.cameras import surface_points
from siren_ns.render.visibility import DepthBuffers, seen_most_by_own


def best_seen_pixels(depth: Tensor, camera: PinholeCameras, own: DepthBuffers,
                     others: list[tuple[Sim3, DepthBuffers]], tolerance: float) -> Tensor:
    """[H, W] bool: pixels of a one-camera render of a submap (camera-z `depth` [H, W], the submap's frame) whose
    surface point the submap's own training cameras saw (`own`, their depth renders), in at least as many
    views as each other submap's cameras did. others: (T_other_submap, that submap's buffers)."""
    X = surface_points(depth.cpu()[None], camera)[0].reshape(-1, 3)
    n, ok = seen_most_by_own(X, own, others, tolerance)
    return (ok & (n > 0)).reshape(depth.shape)
