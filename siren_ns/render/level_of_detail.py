"""Coarser stand-ins for maps rendered at low resolution: many Gaussians smaller than a pixel cost as much to
composite as large ones, but one moment-matched Gaussian per voxel draws nearly the same depth."""

from __future__ import annotations

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.quaternions import quat_to_rotmat, rotmat_to_quat
from siren_ns.geometry.voxels import voxel_ids
from siren_ns.render.cameras import PinholeCameras
from siren_ns.render.visibility import project_into

MAX_OPACITY = 0.999


def merge_in_voxels(gmap: GaussianMap, voxel: float) -> GaussianMap:
    """Gaussians whose largest standard deviation is below `voxel`, merged per cubic cell of side `voxel`: each
    cell's holds its members' opacity-weighted mean and second moment (mean μ = Σ oᵢμᵢ / Σ oᵢ, covariance
    Σ oᵢ(Σᵢ + μᵢμᵢᵀ) / Σ oᵢ − μμᵀ), opacity 1 − Π(1 − oᵢ) (at most 0.999) and the opacity-weighted mean colour.
    Larger Gaussians, and cells of one member, are kept as they were. Higher SH bands and features are dropped:
    the result is for depth and opacity renders.

    -> a map of at most len(gmap) Gaussians on gmap's device (kept ones first, in their order).
    """
    g = gmap.detach().for_depth_renders()
    if not 0 < voxel < float("inf"):
        return g
    small = (g.log_scales.max(1).values < torch.log(torch.tensor(float(voxel)))).nonzero().squeeze(-1)
    if len(small) < 2:
        return g
    vid = voxel_ids(g.means[small].double(), voxel)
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
    per_voxel = lambda x: x.new_zeros((n, *x.shape[1:])).index_add_(0, vid, x)  # noqa: E731 - sums over members
    weight = per_voxel(o)
    mu = per_voxel(o[:, None] * means) / weight[:, None]
    R = quat_to_rotmat(torch.nn.functional.normalize(g.quats[sel].double(), dim=-1))
    second = (R * torch.exp(2 * g.log_scales[sel].double())[:, None, :]) @ R.transpose(-1, -2)
    second = second + means[:, :, None] * means[:, None, :]
    cov = per_voxel(o[:, None, None] * second) / weight[:, None, None] - mu[:, :, None] * mu[:, None, :]
    cov = (cov + cov.transpose(-1, -2)) / 2
    variances, axes = torch.linalg.eigh(cov)
    axes = axes * torch.where(torch.linalg.det(axes) < 0, -1.0, 1.0).to(axes)[:, None, None]
    opacity = (1 - torch.exp(per_voxel(torch.log1p(-o)))).clamp(1e-6, MAX_OPACITY)
    colour = per_voxel(o[:, None] * g.sh_dc[sel].double()) / weight[:, None]
    dt = g.means.dtype
    floor = (1e-3 * voxel) ** 2
    return GaussianMap(
        means=torch.cat((g.means[keep], mu.to(dt))),
        quats=torch.cat((g.quats[keep], rotmat_to_quat(axes).to(dt))),
        log_scales=torch.cat((g.log_scales[keep], (0.5 * torch.log(variances.clamp_min(floor))).to(dt))),
        opacity_logits=torch.cat((g.opacity_logits[keep], torch.logit(opacity).to(dt)[:, None])),
        sh_dc=torch.cat((g.sh_dc[keep], colour.to(dt))),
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
