"""Cameras planned from a map alone: no capture poses, and no known up direction."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.render.cameras import PinholeCameras, intrinsics, look_at, ring_cameras


def principal_frame(points: Tensor, oriented: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Centre [3] and rotation [3, 3] (columns by decreasing spread; the third is the least-spread axis: for a
    room or a scene on the ground, the vertical), and the robust box (lo [3], hi [3]) in that frame.

    oriented: the axes' signs come from the content, not from the eigen-solver (whose signs are arbitrary): the
    third and first axes point along the positive skew of the points (a scene on the ground has its mass low and
    a tail upwards, so the third axis points up), the second completes a right-handed frame. Two maps of one
    place then get frames that agree up to the azimuth, and views planned in them see the place the same way up
    (image descriptors such as XFeat's are not invariant to turning the image upside down)."""
    m = points.double()
    sub = m[torch.randperm(len(m), generator=torch.Generator().manual_seed(0))[:200_000]]
    q = torch.tensor([0.02, 0.98], dtype=torch.float64)
    lo, hi = torch.quantile(sub, q, dim=0)
    inside = ((sub >= lo) & (sub <= hi)).all(-1)
    centre = (lo + hi) / 2
    _, vecs = torch.linalg.eigh(torch.cov((sub[inside] - centre).T))
    R = vecs.flip(-1).contiguous()
    if oriented:
        x = sub[inside] @ R
        skew = ((x - x.mean(0)) ** 3).mean(0)
        for k in (2, 0):
            if skew[k] < 0:
                R[:, k] = -R[:, k]
        R[:, 1] = torch.linalg.cross(R[:, 2], R[:, 0])
    elif torch.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    local = (sub - centre) @ R
    lo_l, hi_l = torch.quantile(local, q, dim=0)
    c_l = (lo_l + hi_l) / 2
    return centre + R @ c_l, R, lo_l - c_l, hi_l - c_l


def plan_views(gmap: GaussianMap, n_outside: int, n_inside: int, width: int, height: int,
               fov_x_deg: float = 60.0, distance: float = 0.7, oriented: bool = False) -> PinholeCameras:
    """Rings around the map's least-spread axis, from both sides of it, looking inwards (at `distance` times
    the robust box diagonal), then views from the centre looking outwards (for maps seen from inside).
    Interleaved, so any prefix covers the map evenly. oriented: in `principal_frame(..., oriented=True)`, so
    that two maps of one place are seen the same way up (their image "up" is the skew-oriented third axis)."""
    centre, R, lo, hi = principal_frame(gmap.means, oriented)
    radius = distance * (hi - lo).norm().item()
    rings = ring_cameras(torch.zeros(3, dtype=torch.float64), radius, n_outside, width, height, fov_x_deg,
                         elevations_deg=(30.0, -30.0, 55.0, -55.0), seed=0) if n_outside > 0 else None
    c2w = [rings.c2w.double()] if rings is not None else []
    if n_inside > 0:
        az = torch.linspace(0, 2 * math.pi, n_inside + 1, dtype=torch.float64)[:-1]
        targets = radius * torch.stack((torch.cos(az), torch.sin(az), torch.zeros_like(az)), -1)
        c2w.append(look_at(torch.zeros_like(targets), targets, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)))
    c2w = torch.cat(c2w)
    key = [i / max(n_outside, 1) for i in range(n_outside)] + [(i + 0.5) / n_inside for i in range(n_inside)]
    order = sorted(range(len(c2w)), key=lambda i: key[i])
    to_world = torch.eye(4, dtype=torch.float64)
    to_world[:3, :3], to_world[:3, 3] = R, centre
    c2w = (to_world @ c2w[order]).float()
    K = intrinsics(fov_x_deg, width, height).expand(len(c2w), 3, 3).clone()
    return PinholeCameras(c2w, K, width, height)


def content_length(gmap: GaussianMap, measure: str = "size", min_opacity: float = 0.3, max_points: int = 100_000) -> float:
    """A length intrinsic to the map's content, in the map's own units (it scales with the map, unlike a fixed
    number, and does not depend on how far the map extends, unlike its box).

    measure: "size", the median over Gaussians of √(s₁s₂), s₁ ≥ s₂ the two largest standard deviations (the
    radius of a surface splat's footprint); or "spacing", the median distance from a Gaussian's centre to its
    nearest neighbour's. Only Gaussians with opacity ≥ `min_opacity` count (floaters and transparent fill should
    not set the scale) when at least 100 do; at most `max_points` of them (a seeded subset) for "size".
    """
    op = gmap.opacities.detach().float().cpu()
    keep = op >= min_opacity
    if int(keep.sum()) < 100:
        keep = torch.ones_like(keep)
    if measure == "size":
        s = gmap.log_scales.detach().float().cpu()[keep]
        s = s[torch.randperm(len(s), generator=torch.Generator().manual_seed(0))[:max_points]]
        top2 = s.topk(2, dim=-1).values
        return float(torch.exp(top2.mean(-1)).median())
    if measure == "spacing":
        from scipy.spatial import cKDTree

        pts = gmap.means.detach().double().cpu()[keep].numpy()
        d, _ = cKDTree(pts).query(pts, k=2)
        return float(torch.from_numpy(d[:, 1]).median())
    raise ValueError(f"unknown content length measure {measure!r}: expected 'size' or 'spacing'")


def image_size_for_length(gmap: GaussianMap, length: float, length_px: float, aspect: float = 0.75,
                          fov_x_deg: float = 60.0, distance: float = 0.7, min_side: int = 64,
                          max_side: int = 1024, multiple: int = 32) -> tuple[int, int, float]:
    """Image (width, height, focal length in pixels) at which `length` (in map units), seen at the depth of the box
    centre from the cameras of `plan_views(gmap, ..., fov_x_deg, distance)`, spans `length_px` pixels: the same
    content then has the same size in pixels in any map, whatever the map's extent. The width is that of a
    `fov_x_deg` view, clamped to [min_side, max_side] (beyond those bounds the pixel scale is not held) and
    rounded to a multiple of `multiple`, height ≈ aspect × width; the focal length is exact (the rounding only
    changes the field of view a little)."""
    _, _, lo, hi = principal_frame(gmap.means)
    depth = distance * (hi - lo).norm().item()
    focal = length_px * depth / max(length, 1e-12)
    t = math.tan(math.radians(fov_x_deg) / 2)
    width = 2.0 * focal * t
    if not min_side <= width <= max_side:
        width = min(max(width, min_side), max_side)
        focal = width / (2 * t)
    w = max(multiple, int(round(width / multiple)) * multiple)
    h = max(multiple, int(round(aspect * w / multiple)) * multiple)
    return w, h, focal


def spread_cameras(c2w: Tensor, count: int) -> Tensor:
    """Indices [min(count, C)] of `count` cameras spread over the capture: farthest-point order on the camera
    centres (scaled by their spread) and forward axes together, from the camera nearest the mean centre.
    c2w: [C, 4, 4] camera-to-world, OpenCV axes. Any prefix of the order covers the capture evenly."""
    c2w = c2w.double()
    centres = c2w[:, :3, 3]
    spread = (centres - centres.mean(0)).norm(dim=-1).median().clamp_min(1e-12)
    key = torch.cat((centres / spread, c2w[:, :3, 2]), -1)  # [C, 6]
    first = int((centres - centres.mean(0)).norm(dim=-1).argmin())
    order, dist = [first], (key - key[first]).norm(dim=-1)
    for _ in range(min(count, len(c2w)) - 1):
        nxt = int(dist.argmax())
        order.append(nxt)
        dist = torch.minimum(dist, (key - key[nxt]).norm(dim=-1))
    return torch.tensor(order, dtype=torch.long)


def cameras_resampled(c2w: Tensor, K: Tensor, size: Tensor, pixels: int) -> PinholeCameras:
    """Cameras with the poses `c2w` [C, 4, 4] and the fields of view of their own intrinsics K [C, 3, 3] at their
    own sizes [C, 2] (width, height), all resampled to one image size of about `pixels` pixels with the first
    camera's aspect ratio (portrait captures stay portrait)."""
    w0, h0 = (float(v) for v in size[0])
    f = math.sqrt(pixels / (w0 * h0))
    width, height = max(8, int(round(w0 * f))), max(8, int(round(h0 * f)))
    Ks = K.double().clone()
    Ks[:, 0] *= width / size[:, 0:1].double()
    Ks[:, 1] *= height / size[:, 1:2].double()
    return PinholeCameras(c2w.float(), Ks.float(), width, height)
