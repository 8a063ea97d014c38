"""Features for maps that have none (plain splatfacto runs, most .ply files): render views planned from the
map itself, encode them, and give each Gaussian the mean feature at its centre over the views that see it."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.render import PinholeCameras, render_map
from siren_ns.render.view_planning import plan_views
from siren_ns.semantics import get_encoder, sample_features


@dataclass
class LiftConfig:
    """Lifting 2D encoder features onto a map's Gaussians from rendered views."""

    encoder: str = "xfeat"
    """Encoder of the rendered views (see `siren_ns.semantics.available_encoders`)."""
    outside_views: int = 16
    """Views from rings around the map's robust box, looking inwards."""
    inside_views: int = 4
    """Views from the box's centre looking outwards (for room-like maps seen from inside)."""
    width: int = 256
    """Width of the rendered views in pixels."""
    height: int = 192
    """Height of the rendered views in pixels."""
    depth_tolerance: float = 0.03
    """A Gaussian is seen by a view when its centre's depth is within this fraction of the rendered depth."""
    time_budget: float = 120.0
    """Stop rendering further views after this many seconds (the views are ordered to cover the map early)."""


def _visible_pixels(means: Tensor, cam: PinholeCameras, depth: Tensor, alpha: Tensor, tol: float):
    """Centres seen by one camera: -> (indices [V], pixel positions [V, 2] (x, y))."""
    w2c = cam.viewmats[0]
    x = means @ w2c[:3, :3].T + w2c[:3, 3]
    z = x[:, 2]
    uv = x[:, :2] / z.clamp_min(1e-9)[:, None] @ cam.K[0, :2, :2].T + cam.K[0, :2, 2]
    inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    idx = torch.nonzero(inside).squeeze(-1)
    px = uv[idx].long()
    d = depth[px[:, 1], px[:, 0]]
    a = alpha[px[:, 1], px[:, 0]]
    seen = (a > 0.5) & ((z[idx] - d).abs() <= tol * d)
    return idx[seen], uv[idx[seen]]


def lift_features(gmap: GaussianMap, cfg: LiftConfig, progress: Callable[[int, int], None] = lambda i, n: None,
                  device: str = "cpu") -> GaussianMap:
    """The map with per-Gaussian features from `cfg.encoder`; Gaussians no view saw take their nearest seen
    neighbour's feature. Raises ValueError when no Gaussian was seen at all."""
    encoder = get_encoder(cfg.encoder)
    cams = plan_views(gmap, cfg.outside_views, cfg.inside_views, cfg.width, cfg.height)
    work = gmap.to(device)
    means = work.means.float()
    total = torch.zeros(len(gmap), encoder.dim, device=device)
    count = torch.zeros(len(gmap), device=device)
    t0 = time.perf_counter()
    for i in range(len(cams)):
        if time.perf_counter() - t0 > cfg.time_budget and count.gt(0).any():
            break
        cam = cams[i].to(device)
        with torch.no_grad():
            out = render_map(work, cam)
            fmap = encoder.encode(out.rgb.clamp(0, 1))[0]
        idx, uv = _visible_pixels(means, cam, out.depth[0, ..., 0], out.alpha[0, ..., 0], cfg.depth_tolerance)
        if len(idx):
            total[idx] += sample_features(fmap, uv, (cam.width, cam.height)).to(total)
            count[idx] += 1
        progress(i + 1, len(cams))
    seen = count > 0
    if not seen.any():
        raise ValueError(f"{gmap.source}: no Gaussian was visible in any of the {len(cams)} planned views")
    feats = total / count.clamp_min(1)[:, None]
    if not seen.all():
        from scipy.spatial import cKDTree

        _, j = cKDTree(means[seen].double().cpu().numpy()).query(means[~seen].double().cpu().numpy(), k=1)
        feats[~seen] = feats[seen][torch.from_numpy(j).to(device)]
    feats = torch.nn.functional.normalize(feats, dim=-1)
    extra = dict(gmap.extra, lifted={"views": int(i + 1), "seen_fraction": float(seen.float().mean())})
    return replace(gmap, features=feats.cpu().half(), encoder=encoder.name, extra=extra)
