"""Rendering: `rasterize` (gsplat on CUDA, pure torch on CPU) and camera helpers."""

from siren_ns.render.cameras import PinholeCameras, cameras_around, intrinsics, look_at, orbit_cameras, ring_cameras
from siren_ns.render.rasterize import RenderOutput, rasterize, render_map

__all__ = ["PinholeCameras", "cameras_around", "ring_cameras", "RenderOutput", "intrinsics", "look_at", "orbit_cameras", "rasterize", "render_map"]
