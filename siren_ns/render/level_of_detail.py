"""Coarser stand-ins for maps rendered at low resolution: many Gaussians smaller than a pixel cost as much to
composite as large ones, but one moment-matched Gaussian per voxel draws nearly the same depth."""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.quaternions import quat_to_rotmat, rotmat_to_quat
from siren_ns.render.cameras import PinholeCameras
from siren_ns.render.visibility import project_into

MAX_OPACITY = 0.999


def _voxel_ids(points: Tensor, voxel: float) -> Tensor:
    """[P] int64 id of each point's cubic cell of side `voxel` (ids 0..V-1, no gaps)."""
    cells = torch.floor((points - points.min(0).values) / voxel).long()
    span = cells.max(0).values + 1
    if float(span.double().prod()) < 2.0**62:
        key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
        return torch.unique(key, return_inverse=True)[1]
    return torch.unique(cells, dim=0, return_inverse=True)[1]


def merge_in_voxels(gmap: GaussianMap, voxel: float) -> GaussianMap:
    """Gaussians whose largest standard deviation is below `voxel`, merged per cubic cell of side `voxel`: each
    cell's holds its members' opacity-weighted mean and second moment (mean μ = Σ oᵢμᵢ / Σ oᵢ, covariance
    Σ oᵢ(Σᵢ + μᵢμᵢᵀ) / Σ oᵢ − μμᵀ), opacity 1 − Π(1 − oᵢ) (at most 0.999) and the opacity-weighted mean colour.
    Larger Gaussians, and cells of one member, are kept as they were. Higher SH bands and features are dropped:
    the result is for depth and opacity renders.

    -> a map of at most len(gmap) Gaussians on gmap's device (kept ones first, in their order).
    """
    g = gmap.detach().without_features()
    g = replace(g, sh_rest=g.sh_rest[:, :0], encoder=None)
    if not 0 < voxel < float("inf"):
        return g
    small = (g.log_scales.max(1).values < torch.log(torch.tensor(float(voxel)))).nonzero().squeeze(-1)
    if len(small) < 2:
        return g
    vid = _voxel_ids(g.means[small].double(), voxel)
    grouped = torch.bincount(vid)[vid] > 1
    sel = small[grouped]
    if len(sel) == 0:
        return g
    vid = torch.unique(vid[grouped], return_inverse=True)[1]
    n = int(vid.max()) + 1
    keep = torch.ones(len(g), dtype=torch.bool, device=g.means.device)
    keep[sel] = False
    means = g.means[sel].double()
    o = g.opacities[sel].double().clamp_max(MAX_OPACITY)
    weight = torch.zeros(n, dtype=torch.float64, device=o.device).index_add_(0, vid, o)
    mu = torch.zeros(n, 3, dtype=torch.float64, device=o.device).index_add_(0, vid, o[:, None] * means)
    mu = mu / weight[:, None]
    R = quat_to_rotmat(torch.nn.functional.normalize(g.quats[sel].double(), dim=-1))
    second = (R * torch.exp(2 * g.log_scales[sel].double())[:, None, :]) @ R.transpose(-1, -2)
    second = second + means[:, :, None] * means[:, None, :]
    cov = torch.zeros(n, 3, 3, dtype=torch.float64, device=o.device).index_add_(0, vid, o[:, None, None] * second)
    cov = cov / weight[:, None, None] - mu[:, :, None] * mu[:, None, :]
    cov = (cov + cov.transpose(-1, -2)) / 2
    variances, axes = torch.linalg.eigh(cov)
    axes = axes * torch.where(torch.linalg.det(axes) < 0, -1.0, 1.0).to(axes)[:, None, None]
    log_transmittance = torch.zeros(n, dtype=torch.float64, device=o.device).index_add_(0, vid, torch.log1p(-o))
    opacity = (1 - torch.exp(log_transmittance)).clamp(1e-6, MAX_OPACITY)
    colour = torch.zeros(n, 3, dtype=torch.float64, device=o.device).index_add_(0, vid, o[:, None] * g.sh_dc[sel].double())
    dt = g.means.dtype
    floor = (1e-3 * voxel) ** 2
    return GaussianMap(
        means=torch.cat((g.means[keep], mu.to(dt))),
        quats=torch.cat((g.quats[keep], rotmat_to_quat(axes).to(dt))),
        log_scales=torch.cat((g.log_scales[keep], (0.5 * torch.log(variances.clamp_min(floor))).to(dt))),
        opacity_logits=torch.cat((g.opacity_logits[keep], torch.logit(opacity).to(dt)[:, None])),
        sh_dc=torch.cat((g.sh_dc[keep], (colour / weight[:, None]).to(dt))),
        sh_rest=g.sh_rest.new_zeros(int(keep.sum()) + n, 0, 3), source=g.source, extra=g.extra)


def nearest_pixel_width(points: Tensor, cams: PinholeCameras, quantile: float = 0.1) -> float:
    """The width of one pixel, in world units, at the depth nearer than which `quantile` of the `points` [P, 3]
    that a view sees lie; the smallest over the views (inf where no view sees a point)."""
    x = points.detach().double().cpu()
    widths = []
    for i in range(len(cams.c2w)):
        _, z, inside = project_into(x, cams.c2w[i].cpu(), cams.K[i].cpu(), cams.width, cams.height)
        z = z[inside]
        if len(z):  # torch.quantile takes at most 2^24 values: an even subsample of a larger map's
            widths.append(float(torch.quantile(z[::len(z) // 2**20 + 1], quantile)) / float(cams.K[i, 0, 0]))
    return min(widths, default=float("inf"))
