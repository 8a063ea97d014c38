"""A ray-cast scene with exactly known surfaces: textured axis-aligned boxes on a textured floor, seen by
a ring of pinhole cameras (optionally with lens distortion), written as a nerfstudio dataset.

For tests of geometry taken from images (triangulated seed points): `surface_distance` gives each point's
distance to the true surfaces. Rendering is exact ray casting in numpy (no Gaussians, no blur), so
textures stay sharp at any resolution and a few hundred pixels square cost milliseconds.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from siren_ns.io.atomic import atomic_path, write_text_atomic
from siren_ns.method.triangulate import normalised_coordinates


@dataclass
class RaycastSceneConfig:
    """Boxes on a floor, cameras on a ring around them."""

    seed: int = 0
    """Seed of the textures, the boxes and the camera jitter."""
    n_boxes: int = 4
    """Boxes standing on the floor."""
    floor_size: float = 4.0
    """Side of the square floor (centred on the origin, z = 0), metres."""
    n_views: int = 16
    """Cameras on the ring."""
    width: int = 320
    """Image width, pixels."""
    height: int = 240
    """Image height, pixels."""
    fov_x_deg: float = 60.0
    """Horizontal field of view."""
    radius: float = 4.0
    """Distance of the cameras from the scene centre."""
    elevations_deg: tuple[float, ...] = (25.0, 40.0)
    """Camera elevations, alternating along the ring."""
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """OpenCV k1, k2, p1, p2 of the lens; nonzero writes an OPENCV camera model."""
    boxes: list = field(default_factory=list)
    """Filled by `make_boxes` when empty: (centre [3], half sizes [3]) per box."""


def make_boxes(cfg: RaycastSceneConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes resting on the floor, inside its middle half, of half sizes 0.2–0.5 m."""
    if cfg.boxes:
        return [(np.asarray(c, float), np.asarray(h, float)) for c, h in cfg.boxes]
    rng = np.random.default_rng(cfg.seed + 1)
    out = []
    for _ in range(cfg.n_boxes):
        h = rng.uniform(0.2, 0.5, 3)
        c = np.array([*rng.uniform(-cfg.floor_size / 4, cfg.floor_size / 4, 2), h[2]])
        out.append((c, h))
    return out


@lru_cache(maxsize=32)
def _texture(seed: int, size: int = 512) -> np.ndarray:
    """[size, size, 3] float in [0, 1]: random colour noise blurred at several scales and summed (blobs of
    many sizes, no repetition)."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size, 3), np.float32)
    for sigma, weight in ((16.0, 0.45), (5.0, 0.35), (1.5, 0.2)):
        noise = cv2.GaussianBlur(rng.random((size, size, 3)).astype(np.float32), (0, 0), sigma)
        noise = (noise - noise.mean()) / (noise.std() + 1e-8)
        tex += weight * noise
    return np.clip(0.5 + 0.18 * tex, 0, 1)


def _sample(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup. uv: [M, 2] in [0, 1] over the texture (clamped) -> [M, 3]."""
    n = tex.shape[0]
    x = np.clip(uv * n - 0.5, 0, n - 1.001)
    i = np.floor(x).astype(np.int64)
    f = x - i
    a, b = tex[i[:, 1], i[:, 0]], tex[i[:, 1], i[:, 0] + 1]
    c, d = tex[i[:, 1] + 1, i[:, 0]], tex[i[:, 1] + 1, i[:, 0] + 1]
    fx, fy = f[:, :1], f[:, 1:]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def look_at_c2w(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[4, 4] camera-to-world, OpenCV axes (z forward, y down), world z up."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def cameras(cfg: RaycastSceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """-> (K [3, 3] in nerfstudio's pixel convention, c2w [N, 4, 4] OpenCV axes)."""
    rng = np.random.default_rng(cfg.seed + 2)
    f = 0.5 * cfg.width / math.tan(math.radians(cfg.fov_x_deg) / 2)
    K = np.array([[f, 0, cfg.width / 2], [0, f, cfg.height / 2], [0, 0, 1.0]])
    centre = np.array([0.0, 0.0, 0.3])
    c2w = []
    for i in range(cfg.n_views):
        az = 2 * math.pi * i / cfg.n_views + 0.1 * rng.random()
        el = math.radians(cfg.elevations_deg[i % len(cfg.elevations_deg)])
        eye = centre + cfg.radius * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        c2w.append(look_at_c2w(eye, centre + 0.3 * (rng.random(3) - 0.5)))
    return K, np.stack(c2w)


def _rays(cfg: RaycastSceneConfig, K: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rays through every pixel centre of one camera, the lens distortion applied. -> (o [3], d [H*W, 3])."""
    u, v = np.meshgrid(np.arange(cfg.width) + 0.5, np.arange(cfg.height) + 0.5)
    uv = np.stack([u.ravel(), v.ravel()], -1)
    xy = normalised_coordinates(uv, K, np.array([*cfg.distortion, 0.0]))
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ c2w[:3, :3].T
    return c2w[:3, 3], d / np.linalg.norm(d, axis=-1, keepdims=True)


def render_view(cfg: RaycastSceneConfig, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 image of the scene: nearest hit of each pixel's ray, textured; sky where none."""
    o, d = _rays(cfg, K, c2w)
    n = len(d)
    t_best = np.full(n, np.inf)
    rgb = np.zeros((n, 3))
    # sky: a smooth gradient (no texture, so no keypoints)
    rgb[:] = 0.55 + 0.35 * np.clip(d[:, 2:3], 0, 1) * np.array([0.4, 0.6, 1.0])
    # floor z = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[:, 2]
    p = o + t[:, None] * d
    hit = (t > 1e-6) & (np.abs(p[:, 0]) <= cfg.floor_size / 2) & (np.abs(p[:, 1]) <= cfg.floor_size / 2)
    t_best[hit] = t[hit]
    rgb[hit] = _sample(_texture(cfg.seed, 1024), p[hit, :2] / cfg.floor_size + 0.5)
    for k, (c, h) in enumerate(make_boxes(cfg)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (c - h - o) / d
            t2 = (c + h - o) / d
        tn = np.minimum(t1, t2).max(1)
        tf = np.maximum(t1, t2).min(1)
        hit = (tn <= tf) & (tn > 1e-6) & (tn < t_best)
        if not hit.any():
            continue
        t_best[hit] = tn[hit]
        p = o + tn[hit, None] * d[hit]
        q = (p - c) / h  # [-1, 1] on the box
        axis = np.argmax(np.abs(q), axis=1)  # the face's normal axis
        uv = np.where(axis[:, None] == 0, q[:, [1, 2]], np.where(axis[:, None] == 1, q[:, [0, 2]], q[:, [0, 1]]))
        face = 2 * axis + (np.take_along_axis(q, axis[:, None], 1)[:, 0] > 0)  # 0..5: one texture region each
        uv = (0.5 + 0.5 * uv) * np.array([1 / 6, 1.0]) + np.stack([face / 6, np.zeros_like(face)], -1)
        rgb[hit] = _sample(_texture(cfg.seed + 100 + k, 512), uv)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(cfg.height, cfg.width, 3)


def surface_distance(points: np.ndarray, cfg: RaycastSceneConfig) -> np.ndarray:
    """Distance of each point ([P, 3]) to the nearest true surface (floor square or box face) -> [P]."""
    p = np.asarray(points, np.float64)
    half = cfg.floor_size / 2
    outside = np.maximum(np.abs(p[:, :2]) - half, 0)
    best = np.sqrt(p[:, 2] ** 2 + (outside ** 2).sum(-1))
    for c, h in make_boxes(cfg):
        q = np.abs(p - c) - h
        out = np.linalg.norm(np.maximum(q, 0), axis=-1)
        inside = np.minimum(q.max(-1), 0)
        best = np.minimum(best, np.abs(out + inside))
    return best


def write_dataset(cfg: RaycastSceneConfig, out_dir, downscales: tuple[int, ...] = ()) -> Path:
    """Render every view into `out_dir/images/frame_*.png` (and `images_<n>/` area-downscaled copies for
    each n in `downscales`) with a nerfstudio transforms.json (one shared intrinsics block, OpenGL axes).
    -> path of transforms.json"""
    import cv2

    out_dir = Path(out_dir)
    K, c2w = cameras(cfg)
    frames = []
    for i in range(len(c2w)):
        im = render_view(cfg, K, c2w[i])
        name = f"frame_{i:05d}.png"
        for n in (1, *downscales):
            folder = out_dir / ("images" if n == 1 else f"images_{n}")
            folder.mkdir(parents=True, exist_ok=True)
            small = im if n == 1 else cv2.resize(im, (cfg.width // n, cfg.height // n), interpolation=cv2.INTER_AREA)
            ok, png = cv2.imencode(".png", small[..., ::-1])
            with atomic_path(folder / name) as tmp:
                tmp.write_bytes(png.tobytes())
        gl = c2w[i] @ np.diag([1.0, -1.0, -1.0, 1.0])
        frames.append({"file_path": f"images/{name}", "transform_matrix": gl.tolist()})
    meta = {"camera_model": "OPENCV" if any(cfg.distortion) else "PINHOLE",
            "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": cfg.width, "h": cfg.height,
            "frames": frames}
    if any(cfg.distortion):
        meta.update(dict(zip(("k1", "k2", "p1", "p2"), cfg.distortion)))
    path = out_dir / "transforms.json"
    write_text_atomic(path, json.dumps(meta, indent=2))
    return path
