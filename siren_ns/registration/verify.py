"""A check of a registration that does not depend on the matches: both maps rendered from the same views.

Where a result is right, the two maps show the same surfaces in their overlap, so their rendered depths agree
wherever both maps draw something. A wrong result (a repeated object matched to its twin, a mirrored or
shifted map, another place) puts different surfaces behind the same pixels. The views look at the region the
result's agreeing correspondences cover, enlarged so that its surroundings are judged too, and both maps are
cropped to that enlarged region, so that content only one map has cannot hide the overlap from the cameras.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.render import render_map
from siren_ns.render.cameras import PinholeCameras, intrinsics, ring_cameras, surface_points
from siren_ns.render.level_of_detail import merge_in_voxels, nearest_pixel_width
from siren_ns.render.view_planning import plan_views, principal_frame
from siren_ns.render.visibility import DepthBuffers, depth_buffers, project_into
from siren_ns.render.views_in_parallel import map_views


@dataclass
class VerifyConfig:
    """Depth agreement of the two maps rendered from shared views of their overlap."""

    enabled: bool = True
    """Render the check (else only the correspondence support decides)."""
    views: int = 6
    """Views on rings around the overlap, looking at it."""
    width: int = 64
    """Width of each view in pixels (the check needs many pixels, not detail)."""
    height: int = 48
    """Height of each view in pixels."""
    enlarge: float = 1.25
    """The robust box of the agreeing correspondences' target points (in its principal frame) is enlarged by
    this factor, so that their surroundings are judged too, before both maps are cropped to it and the views
    are planned around it."""
    depth_tolerance: float = 0.01
    """Two depths agree when they differ by less than this fraction of the target's robust extent."""
    min_alpha: float = 0.5
    """A map draws a pixel when its rendered opacity there is above this."""
    min_pixels: int = 200
    """Fewer pixels drawn by both maps than this: no verdict (the overlap is too small to see)."""
    min_opacity: float = 0.3
    """Only Gaussians at least this opaque are rendered (faint floaters differ between any two maps)."""
    skip_dominant_plane: bool = True
    """Pixels where both maps show the overlap's dominant plane (a floor, a wall) are not counted: a plane
    agrees with itself under any rotation about its normal and any shift along it, so where it fills the
    views it would vouch for such wrong results. Pixels where one map shows the plane and the other
    something in front of it still count."""
    plane_fraction: float = 0.2
    """A plane is dominant when at least this fraction of the target's Gaussians in the overlap lie on it."""
    min_thickness: float = 0.05
    """The agreeing correspondences must not all lie on one plane: their spread across their flattest
    direction (2–98 % range) must be at least this fraction of the target's extent. A plane leaves rotations
    about its normal and shifts along it undetermined. Measured: correct results 0.097–0.19 (generated suites,
    plain and not, the real fox pairs: held-out 0.097, split 0.14); wrong results that passed every other check
    0.0008 (a disjoint pair slid along its floor), 0.026–0.029 (a hard-suite plain pair turned 180° about its
    floor's normal, depth agreement 0.80–0.84) and 0.014–0.017 (a fox map against the other's mirror image: its
    support lies on the scene's plane of symmetry; depth agreement 0.46–0.54)."""
    max_free_space: float = 0.11
    """...and at most this fraction of either map's opaque centres (the other's moved by T) may stand in front of
    the other's rendered surface, by more than `free_space_tolerance`, in views planned around that other map:
    space it saw empty (`free_space_violations`). A map turned or slid onto the other does that; the overlap's
    own depth check, which looks only where the agreeing correspondences are, does not see it. Measured
    (2026-12-22): correct results 0.004–0.006 (easy suite), 0.022–0.037 (hard), 0.022 (held-out fox pair),
    0.076 (stock splatfacto GPU pair, content box); disjoint plain pairs turned 180° onto each other and trusted
    without it 0.14–0.18."""
    free_space_views: int = 16
    """Views planned around each map for that check."""
    free_space_size: int = 128
    """Their width in pixels (height three quarters of it)."""
    free_space_lod_pixels: float = 1.0
    """Those views draw a coarser stand-in of the map (`level_of_detail.merge_in_voxels`): its Gaussians smaller
    than this many pixels at the nearest depths the views see, merged per voxel of that size (0: the map itself).
    Measured on a generated 90k-Gaussian map (2 cores): its 16 views 2.2 → 1.4 s, the free-space fraction of a
    correct result 0.0159 → 0.0163 (2 pixels: 0.8 s, 0.0175). Not used for the depth agreement: its 1 %
    tolerance is too tight (a correct result's agreement 0.74 → 0.66 at 1 pixel)."""
    free_space_tolerance: float = 0.02
    """A centre violates free space when it is nearer the camera than the surface by more than this fraction of
    the target's robust extent."""
    min_agreement: float = 0.3
    """A result is trusted only if at least this fraction of the pixels drawn by both maps agree in depth.
    Measured (scripts/calibrate_trust.py): correct results 0.43 on the real fox pair (maps trained 400 CPU
    steps, rough depth) and 0.65–0.84 on generated pairs; the fox pair shifted by 2 % of its extent 0.13,
    rotated by 5° 0.25."""


@dataclass
class DepthAgreement:
    agreement: float
    """Fraction of the pixels drawn by both maps whose depths agree (nan when `pixels` is 0)."""
    pixels: int
    """Pixels drawn by both maps, over all views."""
    shared_coverage: float
    """Pixels drawn by both over pixels drawn by either: how much of what the views see both maps hold."""
    thickness: float
    """Spread of `focus` across its flattest direction, as a fraction of the target's extent."""
    median_difference: float
    """Median depth difference over the pixels drawn by both, as a fraction of the target's extent."""
    views: int


def in_box(points: Tensor, centre: Tensor, R: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """[P] bool: which points [P, 3] lie in the box [lo, hi] of the frame with origin `centre` and axes R."""
    local = (points.double() - centre) @ R
    return ((local >= lo) & (local <= hi)).all(-1)


def crop_to_box(gmap: GaussianMap, centre: Tensor, R: Tensor, lo: Tensor, hi: Tensor, T: Sim3 | None = None
                ) -> GaussianMap:
    """The Gaussians of `gmap` (moved by T) in the box, moved: cropped first, since moving rotates every
    Gaussian's SH bands."""
    if T is None:
        return gmap.select(in_box(gmap.means, centre, R, lo, hi))
    return gmap.select(in_box(T.apply(gmap.means), centre, R, lo, hi)).transformed(T)


def dominant_plane(points: Tensor, tolerance: float, min_fraction: float, hypotheses: int = 200,
                   seed: int = 0) -> Tensor | None:
    """(a, b, c, d) [4] of the plane n·x + d = 0 (unit n) that the most of `points` [P, 3] lie within
    `tolerance` of, refitted to those points by least squares, when they are at least `min_fraction` of all;
    else None. RANSAC over `hypotheses` seeded point triples, on the points' device."""
    if len(points) < 100:
        return None
    x = points.double()
    g = torch.Generator().manual_seed(seed)
    p = x[torch.randint(len(x), (hypotheses, 3), generator=g).to(x.device)]  # [K, 3, 3]
    n = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], dim=-1)
    length = n.norm(dim=1)
    n = n / length.clamp_min(1e-300)[:, None]
    d = -(n * p[:, 0]).sum(1)
    counts = sum(((chunk @ n.T + d).abs() < tolerance).sum(0) for chunk in x.split(1 << 16))
    counts = torch.where(length > 1e-12 * x.abs().max() ** 2, counts, -1)  # collinear triples
    best = int(counts.argmax())
    inliers = x[(x @ n[best] + d[best]).abs() < tolerance]
    if len(inliers) < max(3, min_fraction * len(x)):
        return None
    c = inliers.mean(0)
    normal = torch.linalg.svd(inliers - c, full_matrices=False).Vh[-1]
    return torch.cat((normal, -(normal @ c)[None]))


def _plane_distance(depth: Tensor, cams: PinholeCameras, plane: Tensor) -> Tensor:
    """|n·X + d| of each pixel's surface point X (camera-z depth) for the plane (n [3], d). depth: [C, H, W]"""
    X = surface_points(depth, cams)
    plane = plane.to(X)
    return (X @ plane[:3] + plane[3]).abs()


def overlap_box(points: Tensor, enlarge: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The robust box of `points` [P, 3] in their principal frame, enlarged by `enlarge` about its centre (no
    side thinner than a thousandth of its diagonal) -> (centre [3], rotation [3, 3], lo [3], hi [3] = −lo)."""
    centre, R, lo, hi = principal_frame(points)
    half = enlarge * (hi - lo).clamp_min(1e-3 * (hi - lo).norm()) / 2
    return centre, R, -half, half


def fill_distance(half: Tensor, fov_x_deg: float) -> float:
    """Distance from a box's centre at which a view of `fov_x_deg` sees the whole box (half-sides `half` [3])."""
    return 1.1 * half.norm().item() / torch.tan(torch.deg2rad(torch.tensor(fov_x_deg / 2))).item()


def box_views(centre: Tensor, R: Tensor, half: Tensor, views: int, width: int, height: int,
              distances: tuple[float, ...] = (1.0,), fov_x_deg: float = 60.0, seed: int = 1) -> PinholeCameras:
    """Views on rings around a box (centre [3], rotation [3, 3] of its frame, half-sides [3]) looking at it: the
    box fills the view at distance 1 (`fill_distance`); the views alternate over `distances` (multiples of that)."""
    rings = ring_cameras(torch.zeros(3, dtype=torch.float64), fill_distance(half, fov_x_deg), views, width, height,
                         fov_x_deg, elevations_deg=(35.0, -35.0, 65.0, -65.0), seed=seed)
    c2w = rings.c2w.double()
    factor = torch.tensor([distances[i % len(distances)] for i in range(views)], dtype=torch.float64)
    c2w[:, :3, 3] *= factor[:, None]
    to_world = torch.eye(4, dtype=torch.float64)
    to_world[:3, :3], to_world[:3, 3] = R, centre
    c2w = (to_world @ c2w).float()
    K = intrinsics(fov_x_deg, width, height).expand(len(c2w), 3, 3).clone()
    return PinholeCameras(c2w, K, width, height)


def overlap_views(points: Tensor, views: int, width: int, height: int, enlarge: float,
                  distances: tuple[float, ...] = (1.0,), fov_x_deg: float = 60.0,
                  seed: int = 1) -> tuple[PinholeCameras, Tensor, Tensor, Tensor, Tensor]:
    """`box_views` of the robust box of `points` [P, 3] (target frame), enlarged by `enlarge` (`overlap_box`).

    -> (cameras, centre [3], rotation [3, 3] of the box's principal frame, lo [3], hi [3] of the enlarged box)
    """
    centre, R, lo, hi = overlap_box(points, enlarge)
    return box_views(centre, R, hi, views, width, height, distances, fov_x_deg, seed), centre, R, lo, hi


def depth_agreement(source: GaussianMap, target: GaussianMap, T_target_source: Sim3, focus: Tensor,
                    cfg: VerifyConfig, target_extent: float, device: str = "cpu") -> DepthAgreement:
    """Render both maps (the source moved by T) from views around `focus` [P, 3] (target-frame points of the
    overlap: the agreeing correspondences' target ends) and compare their depths; the renders run on
    `device`, the comparison on the CPU."""
    if len(focus) < 10:
        return DepthAgreement(float("nan"), 0, 0.0, 0.0, float("nan"), 0)
    cams, centre, R, lo, hi = overlap_views(focus.double(), cfg.views, cfg.width, cfg.height, cfg.enlarge)
    thickness = float(hi[2] - lo[2]) / cfg.enlarge / target_extent
    # stripped before the source is moved, which would rotate the SH bands a depth render does not read
    opaque = lambda m: m.select(m.opacities >= cfg.min_opacity)  # noqa: E731
    moved = opaque(crop_to_box(source.for_depth_renders(), centre, R, lo, hi, T_target_source))
    tgt = opaque(crop_to_box(target.for_depth_renders(), centre, R, lo, hi))
    if len(moved) == 0 or len(tgt) == 0:
        return DepthAgreement(float("nan"), 0, 0.0, thickness, float("nan"), len(cams))
    tol = cfg.depth_tolerance * target_extent
    with torch.no_grad():
        dev = torch.device(device)
        on_dev = cams.to(dev)
        a, b = (render_map(m.to(dev), on_dev, depth_only=True) for m in (tgt, moved))
    da, db = a.depth[..., 0].cpu(), b.depth[..., 0].cpu()
    drawn_a, drawn_b = a.alpha[..., 0].cpu() > cfg.min_alpha, b.alpha[..., 0].cpu() > cfg.min_alpha
    both, either = drawn_a & drawn_b, drawn_a | drawn_b
    plane = dominant_plane(tgt.means, tol, cfg.plane_fraction) if cfg.skip_dominant_plane else None
    if plane is not None:
        on_a = _plane_distance(da, cams, plane) < tol
        on_b = _plane_distance(db, cams, plane) < tol
        both &= ~(on_a & on_b)
    n = int(both.sum())
    diff = (da - db).abs()[both]
    return DepthAgreement(float((diff < tol).sum()) / n if n else float("nan"), n,
                          n / max(int(either.sum()), 1), thickness,
                          float(diff.median()) / target_extent if n else float("nan"), len(cams))


@dataclass
class SeenSpace:
    """One map's surface as views planned around it see it, in the map's own frame: what
    `free_space_violations` holds the other map's centres against. It does not depend on the transform, so one
    per map serves every candidate of a registration."""

    centres: Tensor
    """[P, 3] float64 the map's opaque centres (opacity ≥ `min_opacity`)."""
    buffers: DepthBuffers
    """Its depth in `free_space_views` views of `free_space_size` pixels across, planned around it."""


def seen_space(gmap: GaussianMap, cfg: VerifyConfig, device="cpu") -> SeenSpace:
    m = gmap.select(gmap.opacities >= cfg.min_opacity).without_features()
    W = cfg.free_space_size
    H = max(1, round(0.75 * W))
    # under 10 centres free_space_violations measures nothing: no views to plan
    cams = plan_views(m, cfg.free_space_views, 0, W, H, oriented=True) if len(m) >= 10 else None
    drawn = merge_in_voxels(m, cfg.free_space_lod_pixels * nearest_pixel_width(m.means, cams)) if cams is not None else m
    buffers = (depth_buffers(drawn, cams.c2w, cams.K, torch.tensor([[W, H]] * len(cams.c2w)), W, cfg.min_alpha, device)
               if cams is not None else DepthBuffers(torch.zeros(0, 4, 4), torch.zeros(0, 3, 3), []))
    return SeenSpace(m.means.detach().double().cpu(), buffers)


def _in_front(buffers: DepthBuffers, points: Tensor, tolerance: float) -> tuple[int, int]:
    """Of `points` [P, 3] projecting where the buffers' map draws: (how many stand in front of its surface by more
    than `tolerance`, how many projected there), summed over the views."""
    front = counted = 0
    for i, d in enumerate(buffers.depth):
        uv, z, inside = project_into(points, buffers.c2w[i], buffers.K[i], d.shape[1], d.shape[0])
        surface = d[uv[inside, 1].long(), uv[inside, 0].long()].double()
        drawn = torch.isfinite(surface)
        counted += int(drawn.sum())
        front += int(((z[inside] < surface - tolerance) & drawn).sum())
    return front, counted


def free_space_violations(source: GaussianMap, target: GaussianMap, T_target_source: Sim3, cfg: VerifyConfig,
                          target_extent: float, device: str = "cpu", seen: dict | None = None) -> float:
    """The larger of the two fractions: the moved source's opaque centres in front of the target's surface in
    views planned around the target, and the target's in front of the moved source's in views planned around
    it (nan when no centre projects where the other draws). seen: a dict of the two maps' `SeenSpace`
    ('source', 'target'), filled on first use: pass the same one for every transform between the same two maps
    (and config) so that each map is rendered once."""
    seen = {} if seen is None else seen
    maps = {"source": source, "target": target}
    missing = [key for key in maps if key not in seen]
    with torch.no_grad():  # the two maps at once on a CPU (the demo pair: 1.36 → 1.14 s)
        seen.update(zip(missing, map_views(lambda key: seen_space(maps[key], cfg, device), missing, device)))
    src, tgt = seen["source"], seen["target"]
    if len(tgt.centres) < 10 or len(src.centres) < 10:
        return float("nan")
    tol = cfg.free_space_tolerance * target_extent
    # The source's views are planned around it in its own frame: the moved source's, moved back.
    fractions = []
    for buffers, points, tolerance in ((tgt.buffers, T_target_source.apply(src.centres), tol),
                                       (src.buffers, T_target_source.inverse().apply(tgt.centres),
                                        tol / T_target_source.s)):
        front, counted = _in_front(buffers, points, tolerance)
        fractions.append(front / counted if counted else float("nan"))
    return max(fractions) if all(f == f for f in fractions) else float("nan")
