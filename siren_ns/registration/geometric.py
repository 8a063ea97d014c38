"""The geometric route: FPFH descriptors of a map's Gaussian centres, for maps whose features do not match.

FPFH radii are absolute lengths, so each map is described at lengths relative to its own robust extent (the
extent ratio of the two maps is also the first guess of their scale). The centres are first thinned to one
point per voxel, so that the two maps' densities do not enter the histograms. Normals come from the Gaussians
themselves where they are flat discs (a 3DGS map carries its surface normals in its shortest axes) and from
the local point spread elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from siren_ns.geometry.quaternions import quat_to_rotmat
from siren_ns.geometry.voxels import voxel_ids


@dataclass
class GeometricConfig:
    """FPFH on Gaussian centres; lengths are fractions of each map's own robust extent."""

    voxel: float = 0.01
    """The centres are thinned to one point (their mean) per voxel of this size."""
    normal_radius: float = 0.03
    """Radius of the local point spread that gives normals where the Gaussians are not flat."""
    fpfh_radius: float = 0.10
    """Radius of the FPFH histograms."""
    max_neighbours: int = 100
    """Neighbours per FPFH histogram, at most."""
    flatness: float = 0.3
    """A Gaussian is a flat disc, whose shortest axis is its normal, when its shortest scale is below this
    fraction of its middle one."""


@dataclass
class GeometricPoints:
    points: Tensor
    """[V, 3] float64 voxel means of the centres."""
    descriptors: Tensor
    """[V, 33] FPFH histograms, L2-normalised."""
    flat_normals: float
    """Fraction of the points whose normal came from a flat Gaussian."""


def gaussian_normals(quats: Tensor, log_scales: Tensor, flatness: float) -> tuple[Tensor, Tensor]:
    """Shortest axis of each Gaussian and whether it is a flat disc.

    quats: [N, 4] wxyz, log_scales: [N, 3] -> normals [N, 3] float64, flat [N] bool
    """
    R = quat_to_rotmat(quats.double())
    ls = log_scales.double()
    order = torch.argsort(ls, dim=-1)
    normals = torch.gather(R, 2, order[:, None, :1].expand(-1, 3, 1))[..., 0]
    srt = ls.gather(1, order)
    flat = (srt[:, 0] - srt[:, 1]) < np.log(flatness)
    return normals, flat


def describe(means: Tensor, quats: Tensor, log_scales: Tensor, extent: float, cfg: GeometricConfig) -> GeometricPoints:
    """FPFH of the voxel-thinned centres. means: [N, 3], quats: [N, 4], log_scales: [N, 3]; extent: the map's
    robust extent."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    pts = means.double()
    voxel = cfg.voxel * extent
    inv = voxel_ids(pts, voxel)
    n_vox = int(inv.max()) + 1
    counts = torch.zeros(n_vox, dtype=torch.float64).index_add_(0, inv, torch.ones(len(pts), dtype=torch.float64))
    centres = torch.zeros(n_vox, 3, dtype=torch.float64).index_add_(0, inv, pts) / counts[:, None]

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres.numpy()))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius * extent, max_nn=30))
    normals = torch.from_numpy(np.asarray(pcd.normals).copy())
    g_normals, flat = gaussian_normals(quats, log_scales, cfg.flatness)
    if flat.any():
        d, j = cKDTree(pts[flat].numpy()).query(centres.numpy(), k=1, distance_upper_bound=voxel)
        near = torch.from_numpy(d < voxel)
        if near.any():
            gn = g_normals[flat][torch.from_numpy(j[d < voxel])]
            sign = torch.sign((gn * normals[near]).sum(-1, keepdim=True))
            normals[near] = gn * torch.where(sign == 0, torch.ones_like(sign), sign)
        flat_fraction = float(near.double().mean())
    else:
        flat_fraction = 0.0
    pcd.normals = o3d.utility.Vector3dVector(normals.numpy())
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius * extent, max_nn=cfg.max_neighbours))
    desc = torch.nn.functional.normalize(torch.from_numpy(np.asarray(f.data).T.copy()).float(), dim=-1)
    return GeometricPoints(centres, desc, flat_fraction)
