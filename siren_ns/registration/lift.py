"""Features for maps that have none (plain splatfacto runs, most .ply files): render views planned from the
map itself, encode them, and give each Gaussian the average of the 2D features of the pixels it renders into,
weighted by its alpha-blending weights there (the learning-free uplifting of LUDVIG, Marrie et al.):

    f_i = Σ_views Σ_pixels w_ip F(p) / Σ_views Σ_pixels w_ip,   w_ip = α_i(p) T_i(p).

Rendered per-Gaussian channels X are Σ_i w_ip X_i at pixel p, so Σ_p w_ip F(p) is the gradient of
Σ_p ⟨F(p), rendered(p)⟩ with respect to X: one backward pass of a feature render, on gsplat as on our CPU
compositor, with the normaliser Σ_p w_ip as one more channel (F = 1). The RGB the encoder sees comes from the
same render (X = 0 adds nothing to it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Callable, Literal, Optional

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.render import PinholeCameras, rasterize
from siren_ns.render.rasterize import blend_weights
from siren_ns.render.view_planning import (cameras_resampled, content_length, image_size_for_length, plan_views,
                                           spread_cameras)
from siren_ns.semantics import get_encoder, upsample

if TYPE_CHECKING:
    from siren_ns.io.training_cameras import TrainingCameras


@dataclass
class LiftConfig:
    """Lifting 2D encoder features onto a map's Gaussians from rendered views, weighted by blending weights."""

    encoder: str = "xfeat"
    """Encoder of the rendered views (see `siren_ns.semantics.available_encoders`)."""
    outside_views: int = 16
    """Views from rings around the map's robust box, looking inwards."""
    inside_views: int = 4
    """Views from the box's centre looking outwards (for room-like maps seen from inside)."""
    oriented: bool = True
    """Plan the views in the map's skew-oriented principal frame (`principal_frame(..., oriented=True)`), so that
    two maps of one place are rendered the same way up; otherwise the eigen-solver's arbitrary axis signs turn
    one map's views upside down in about half of all pairs, and upright/upside-down descriptors do not match."""
    planning: Literal["box", "content"] = "box"
    """Image size of the views: "box", `width` x `height` whatever the map (the views are placed by the map's
    box, so a map's content is seen at a pixel scale set by its extent); "content", sized so that the map's
    content length (`content_measure`) spans `length_px` pixels, the same in any map whatever its extent."""
    width: int = 256
    """Width of the rendered views in pixels ("box" planning; "content" planning keeps its aspect ratio)."""
    height: int = 192
    """Height of the rendered views in pixels ("box" planning)."""
    content_measure: Literal["size", "spacing"] = "size"
    """Content length of "content" planning: "size", the median footprint radius of the opaque Gaussians;
    "spacing", the median distance between neighbouring centres."""
    length_px: float = 1.5
    """Pixels the content length spans at the depth of the box centre ("content" planning)."""
    max_side: int = 640
    """Largest image width of "content" planning (bounds time and memory; beyond it the pixel scale is not held)."""
    image_scales: tuple[float, ...] = (1.0,)
    """Pooling over pixel scales: the encoder sees each render resampled by each of these factors, and F(p) is the
    mean of the results (brought back to the render's pixels). One render per view whatever their number."""
    rotations: int = 4
    """Pooling over image rotations: the encoder also sees the render turned by 360°/rotations, 2·360°/rotations,
    ..., and F(p) is the mean of the features read back at each pixel (1: none; 4: quarter turns). Local
    descriptors such as XFeat's are not rotation-invariant, and two real maps' views need not share their "up"
    (the principal axes of the two fox maps are 44° apart); on generated pairs, whose frames agree, 1 matches
    more pairs, but 4 is what makes real pairs match (`scripts/bench_lift.py`)."""
    weights_resolution: float = 0.5
    """Resolution of the weight pass relative to the render the encoder sees. 1: one render gives both the RGB and
    the weights (exactly Σ_p w_ip F(p) over the render's pixels); below 1, the RGB is rendered alone and the
    feature pass runs at this fraction of its size, F area-averaged to it (cheaper: the pass costs about in
    proportion to its pixels, and F is at the encoder's coarser resolution anyway)."""
    views_from: Literal["auto", "plan", "cameras"] = "auto"
    """Where the views are: "plan", planned from the map alone (rings around its box, `plan_views`); "cameras",
    at the poses of the map's training cameras (where it is reliable), `outside_views` + `inside_views` of them
    spread over the capture (`spread_cameras`), each with its own field of view, at `width` x `height` pixels'
    worth (the photos' aspect ratio kept); "auto", "cameras" where a map brings at least 4 of them, else
    "plan"."""
    facing_min_cos: float = 0.2
    """"plan" views of a map whose training cameras are known and look one way on average (a wall, a façade: a
    scene captured from one side, which from behind is a mess of needles): only views within this cosine of
    their mean viewing direction are kept; twice the views are planned and the first that pass are used (at most
    as many as `outside_views` + `inside_views`)."""
    min_weight: float = 1e-3
    """A Gaussian counts as seen when its blending weights over all views sum to at least this (in pixels);
    the others take their nearest seen neighbour's feature."""
    time_budget: float = 900.0
    """Stop rendering further views after this many seconds (the views are ordered to cover the map early). A
    safety cap for very large maps on a CPU, not a speed setting: a budget that cuts views makes the features,
    and so the trust decision, depend on the machine's load (with 120 s, one hard-suite pair lifted twice under
    different loads came out at 28 % and 32 % coverage). 20 views of a 20k-Gaussian map took 45–125 s on 2
    cores before the CPU path summed blending weights directly (1.7x faster since)."""


def weighted_feature_sums(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    sh: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    features_of: Callable[[Tensor], Tensor],
    dim: int,
    sh_degree: Optional[int] = None,
    backend: str = "auto",
) -> tuple[Tensor, Tensor, Tensor]:
    """One view: its RGB, and every Gaussian's sum of the view's 2D features weighted by its blending weights.

    means: [N, 3]; quats: [N, 4] wxyz; scales: [N, 3] (not log); opacities: [N]; sh: [N, K, 3] SH coefficients
    (or [N, 3] RGB with sh_degree None); viewmat: [4, 4] world-to-camera (OpenCV axes); K: [3, 3];
    features_of: rgb [H, W, 3] (this view's render, in [0, 1]) -> F [H, W, dim], the 2D feature at each pixel.
    -> (rgb [H, W, 3], sums [N, dim] = Σ_p w_ip F(p), weights [N] = Σ_p w_ip), w_ip = α_i(p) T_i(p) the weight
    with which `rasterize` composites Gaussian i into pixel p. On the torch path the weights are summed directly
    (`blend_weights`); on gsplat, one feature render and its backward pass.
    """
    N = means.shape[0]
    args = [t.detach() for t in (means, quats, scales, opacities, sh)]
    if backend == "torch" or (backend == "auto" and not means.is_cuda):
        # The torch path's weights themselves: the sums of the backward pass below, for a fraction of the work.
        bw = blend_weights(*args, viewmat, K, width, height, sh_degree=sh_degree)
        rgb = bw.composite(bw.colors, height * width).reshape(height, width, 3).clamp(0, 1)
        sums_of = lambda G: bw.splat_back(G.reshape(height * width, -1), N)  # noqa: E731
    else:
        X = torch.zeros(N, dim + 1, dtype=means.dtype, device=means.device, requires_grad=True)
        with torch.enable_grad():
            out = rasterize(*args, viewmat[None], K[None], width, height, sh_degree=sh_degree, features=X,
                            backend=backend)
        rgb = out.rgb[0].detach().clamp(0, 1)
        sums_of = lambda G: torch.autograd.grad(out.features[0], X, grad_outputs=G)[0]  # noqa: E731
    with torch.no_grad():
        F = features_of(rgb).to(means.dtype)
    if tuple(F.shape) != (height, width, dim):
        raise ValueError(f"features_of returned {tuple(F.shape)}, expected {(height, width, dim)}")
    sums = sums_of(torch.cat((F, F.new_ones(height, width, 1)), -1))
    return rgb, sums[:, :dim], sums[:, dim]


def _turn_grid(H: int, W: int, theta: float, device) -> tuple[Tensor, Tensor]:
    """grid_sample coordinates [H, W, 2] (align_corners=False) of the points R(theta)·p of an H x W image, p its
    pixel centres relative to the image centre, and whether they lie inside the image [H, W]."""
    y, x = torch.meshgrid(torch.arange(H, device=device) + 0.5 - H / 2, torch.arange(W, device=device) + 0.5 - W / 2,
                          indexing="ij")
    c, s = math.cos(theta), math.sin(theta)
    gx, gy = (c * x - s * y) / (W / 2), (s * x + c * y) / (H / 2)
    return torch.stack((gx, gy), -1), (gx.abs() < 1) & (gy.abs() < 1)


def pooled_features(encoder, rgb: Tensor, image_scales=(1.0,), rotations: int = 1) -> Tensor:
    """The encoder's features of one render at each of its pixels, pooled over resampled and turned copies.

    rgb: [H, W, 3] in [0, 1] -> [H, W, D] unit features: the normalised sum over factors s in `image_scales` and
    turns θ_k = 2πk / rotations of the encoder's features of the render resampled by s and turned by θ_k, read back
    at each pixel's turned position (bilinear; `upsample` for quarter turns, which are exact). A turned copy
    that is not a quarter turn keeps its canvas: pixels it turns out of the image take no part."""
    if rotations < 1:
        raise ValueError(f"rotations must be at least 1, got {rotations}")
    H, W = rgb.shape[:2]
    acc = None
    for s in image_scales:
        img = rgb
        if s != 1.0:
            size = (max(8, round(H * s)), max(8, round(W * s)))
            img = torch.nn.functional.interpolate(rgb.permute(2, 0, 1)[None], size, mode="bilinear",
                                                  align_corners=False, antialias=s < 1)[0].permute(1, 2, 0)
        for k in range(rotations):
            quarter = 4 * k / rotations
            if quarter == int(quarter):
                q = int(quarter)
                f = encoder.encode(torch.rot90(img, q, dims=(0, 1))[None].contiguous())[0]
                f = upsample(torch.rot90(f, -q, dims=(0, 1)).contiguous(), H, W)
            else:
                theta = 2 * math.pi * k / rotations
                h, w = img.shape[:2]
                grid, _ = _turn_grid(h, w, -theta, img.device)  # the turned copy's pixel p shows R(-θ)p
                turned = torch.nn.functional.grid_sample(img.permute(2, 0, 1)[None], grid[None], mode="bilinear",
                                                         padding_mode="zeros", align_corners=False)
                fm = encoder.encode(turned[0].permute(1, 2, 0)[None].contiguous())[0]  # [h', w', D]
                grid, inside = _turn_grid(H, W, theta, img.device)  # pixel p of the render lies at R(θ)p there
                f = torch.nn.functional.grid_sample(fm.permute(2, 0, 1)[None].float(), grid[None], mode="bilinear",
                                                    padding_mode="border", align_corners=False)[0].permute(1, 2, 0)
                f = torch.nn.functional.normalize(f, dim=-1) * inside[..., None]
            acc = f if acc is None else acc + f
    return torch.nn.functional.normalize(acc, dim=-1)


def captured_direction(c2w: Tensor, min_norm: float = 0.3) -> Optional[Tensor]:
    """The mean viewing direction of a map's training cameras, or None when they look every way (their unit
    forward axes average to less than `min_norm`: an object captured all around).
    c2w: [C, 4, 4] camera-to-world, OpenCV axes -> [3] unit float64, or None"""
    mean = c2w[:, :3, 2].double().mean(0)
    return mean / mean.norm() if mean.norm() >= min_norm else None


def lift_views(gmap: GaussianMap, cfg: LiftConfig,
               training: Optional["TrainingCameras"] = None) -> tuple[PinholeCameras, str]:
    """The views lifting renders, in order (any prefix covers the map evenly), and where they come from in words
    ("training cameras", "planned on the captured side", "planned").
    training: the map's training cameras in its frame (`map_training_cameras`), or None. With "cameras" (or
    "auto") views, a spread subset of them; with "plan" views of a map whose cameras look one way
    (`captured_direction`), only planned views within `cfg.facing_min_cos` of that direction (out of twice as
    many planned; the usual plan when fewer than two pass)."""
    if cfg.views_from not in ("auto", "plan", "cameras"):
        raise ValueError(f"unknown lifting views {cfg.views_from!r}: expected 'auto', 'plan' or 'cameras'")
    n_views = cfg.outside_views + cfg.inside_views
    if cfg.views_from == "cameras" and training is None:
        raise ValueError("lifting views from training cameras (views_from 'cameras'), but the map has none")
    if training is not None and (cfg.views_from == "cameras" or (cfg.views_from == "auto" and len(training) >= 4)):
        idx = spread_cameras(training.c2w, n_views)
        return cameras_resampled(training.c2w[idx], training.K[idx], training.size[idx],
                                 cfg.width * cfg.height), "training cameras"
    if cfg.planning == "box":
        width, height, focal = cfg.width, cfg.height, None
    elif cfg.planning == "content":
        width, height, focal = image_size_for_length(gmap, content_length(gmap, cfg.content_measure), cfg.length_px,
                                                     aspect=cfg.height / cfg.width, max_side=cfg.max_side)
    else:
        raise ValueError(f"unknown view planning {cfg.planning!r}: expected 'box' or 'content'")
    cams, how = None, "planned"
    facing = None if training is None else captured_direction(training.c2w)
    if facing is not None:
        more = plan_views(gmap, 2 * cfg.outside_views, 2 * cfg.inside_views, width, height, oriented=cfg.oriented)
        ok = torch.nonzero(more.c2w[:, :3, 2].double() @ facing.double().cpu() > cfg.facing_min_cos).squeeze(-1)
        if len(ok) >= 2:
            cams, how = more[ok[:n_views]], "planned on the captured side"
    if cams is None:
        cams = plan_views(gmap, cfg.outside_views, cfg.inside_views, width, height, oriented=cfg.oriented)
    if focal is not None:
        cams.K[:, 0, 0] = cams.K[:, 1, 1] = focal
    return cams, how


def lift_sums(gmap: GaussianMap, cfg: LiftConfig, progress: Callable[[int, int], None] = lambda i, n: None,
              device: str = "cpu", training: Optional["TrainingCameras"] = None) -> tuple[Tensor, Tensor, dict]:
    """Σ over the views of `lift_views` of `weighted_feature_sums`, within `cfg.time_budget`.
    -> (sums [N, D], weights [N], stats: encoder name, views rendered, image sizes, seconds)"""
    encoder = get_encoder(cfg.encoder)
    views, how = lift_views(gmap, cfg, training)
    work = gmap.detach().to(device)
    means, quats, scales, opac, sh = work.means.float(), work.quats.float(), work.scales.float(), work.opacities.float(), work.sh.float()
    sums = torch.zeros(len(gmap), encoder.dim, device=device)
    weights = torch.zeros(len(gmap), device=device)
    t0 = time.perf_counter()
    done = 0
    W, H = views.width, views.height
    for i in range(len(views)):
        if time.perf_counter() - t0 > cfg.time_budget and bool((weights >= cfg.min_weight).any()):
            break
        cam = views[i].to(device)
        vm, K = cam.viewmats[0].float(), cam.K[0].float()
        if cfg.weights_resolution == 1.0:
            def features_of(rgb: Tensor) -> Tensor:
                return pooled_features(encoder, rgb, cfg.image_scales, cfg.rotations)

            _, s, w = weighted_feature_sums(means, quats, scales, opac, sh, vm, K, W, H, features_of, encoder.dim,
                                            sh_degree=work.sh_degree)
        else:
            with torch.no_grad():
                rgb = rasterize(means, quats, scales, opac, sh, vm[None], K[None], W, H, sh_degree=work.sh_degree).rgb[0]
                F = pooled_features(encoder, rgb.clamp(0, 1), cfg.image_scales, cfg.rotations)
            w_, h_ = max(8, round(W * cfg.weights_resolution)), max(8, round(H * cfg.weights_resolution))
            K_ = K.clone()
            K_[0] *= w_ / W
            K_[1] *= h_ / H
            F_ = torch.nn.functional.interpolate(F.permute(2, 0, 1)[None], (h_, w_), mode="area")[0].permute(1, 2, 0)
            F_ = torch.nn.functional.normalize(F_, dim=-1)
            _, s, w = weighted_feature_sums(means, quats, scales, opac, sh, vm, K_, w_, h_, lambda _: F_, encoder.dim,
                                            sh_degree=work.sh_degree)
        sums += s
        weights += w
        done += 1
        progress(done, len(views))
    stats = {"encoder": encoder.name, "views": done, "planned_views": len(views), "views_from": how, "image_size": [W, H],
             "seconds": time.perf_counter() - t0}
    return sums, weights, stats


def features_from_sums(means: Tensor, sums: Tensor, weights: Tensor, min_weight: float) -> tuple[Tensor, Tensor]:
    """Unit features from weighted sums; Gaussians whose weights sum below `min_weight` take their nearest seen
    neighbour's. means: [N, 3]; sums: [N, D]; weights: [N] -> (features [N, D] float32, seen [N] bool).
    Raises ValueError when no Gaussian was seen."""
    seen = weights >= min_weight
    if not seen.any():
        raise ValueError("no Gaussian was visible in any planned view")
    feats = fill_from_nearest(means, sums / weights.clamp_min(1e-12)[:, None], seen)
    return torch.nn.functional.normalize(feats, dim=-1), seen


def fill_from_nearest(means: Tensor, values: Tensor, known: Tensor) -> Tensor:
    """`values` [N, D] with each row where `known` [N] is False replaced by that of the nearest known Gaussian
    (means [N, 3]); `known` must have a True."""
    if known.all():
        return values
    from scipy.spatial import cKDTree

    m, known = means.detach().double().cpu(), known.cpu()
    _, j = cKDTree(m[known].numpy()).query(m[~known].numpy(), k=1)
    values = values.clone()
    values[~known.to(values.device)] = values[known.to(values.device)][torch.from_numpy(j).to(values.device)]
    return values


def lift_features(gmap: GaussianMap, cfg: LiftConfig, progress: Callable[[int, int], None] = lambda i, n: None,
                  device: str = "cpu", training: Optional["TrainingCameras"] = None) -> GaussianMap:
    """The map with per-Gaussian unit features (float16) from `cfg.encoder`, each the blending-weighted average
    of the 2D features of the pixels it renders into over the views of `lift_views` (`training`: the map's
    training cameras in its frame, or None); Gaussians no view saw take their nearest seen neighbour's feature.
    progress(i, n) after each view. Raises ValueError when no Gaussian was seen."""
    near_origin, c = gmap.centred()  # features do not depend on the frame; renders far from the origin lose them
    if training is not None:
        training = training.moved(Sim3.translation(-c))
    sums, weights, stats = lift_sums(near_origin, cfg, progress, device, training)
    try:
        feats, seen = features_from_sums(near_origin.means.to(device), sums, weights, cfg.min_weight)
    except ValueError:
        raise ValueError(f"{gmap.source}: no Gaussian was visible in any of the {stats['views']} rendered views") from None
    encoder = stats.pop("encoder")
    lifted = dict(stats, method="blending weights", planning=cfg.planning, image_scales=list(cfg.image_scales),
                  rotations=cfg.rotations, seen_fraction=float(seen.float().mean()))
    extra = dict(gmap.extra, lifted=lifted)
    return replace(gmap, features=feats.cpu().half(), encoder=encoder, extra=extra)
