from __future__ import annotations

import math

import torch

from siren_ns.geometry.quaternions import quat_to_rotmat
from siren_ns.render.cameras import PinholeCameras, intrinsics, look_at
from siren_ns.render.level_of_detail import merge_in_voxels, nearest_pixel_width
from siren_ns.render.visibility import depth_buffers

from conftest import random_map, wall_map


def _covariances(gmap):
    R = quat_to_rotmat(torch.nn.functional.normalize(gmap.quats.double(), dim=-1))
    return R @ torch.diag_embed(torch.exp(2 * gmap.log_scales.double())) @ R.transpose(-1, -2)


def _reference_merge(gmap, voxel):
    """One cell at a time: {cell: (mean, covariance, opacity)} of the cells with two or more small members,
    and the indices of the Gaussians kept as they were."""
    cells: dict[tuple, list[int]] = {}
    small = [i for i in range(len(gmap)) if float(gmap.scales[i].max()) < voxel]
    lo = gmap.means[small].double().min(0).values  # the grid starts at the small Gaussians' corner
    kept = sorted(set(range(len(gmap))) - set(small))
    for i in small:
        key = tuple(int(v) for v in torch.floor((gmap.means[i].double() - lo) / voxel))
        cells.setdefault(key, []).append(i)
    cov_all, out = _covariances(gmap), {}
    for key, idx in cells.items():
        if len(idx) == 1:
            kept.append(idx[0])
            continue
        o = gmap.opacities[idx].double()
        x = gmap.means[idx].double()
        mu = (o[:, None] * x).sum(0) / o.sum()
        second = sum(o[k] * (cov_all[i] + torch.outer(x[k], x[k])) for k, i in enumerate(idx)) / o.sum()
        out[key] = (mu, second - torch.outer(mu, mu), 1 - float(torch.prod(1 - o)))
    return out, sorted(kept)


def test_merging_keeps_each_voxels_mean_second_moment_and_opacity():
    gmap = random_map(400, seed=3, spread=0.3, size=0.02)
    voxel = 0.1
    merged = merge_in_voxels(gmap, voxel)
    cells, kept = _reference_merge(gmap, voxel)
    assert len(merged) == len(kept) + len(cells) < len(gmap)
    assert torch.equal(merged.means[:len(kept)], gmap.means[kept])
    assert merged.features is None and merged.sh_rest.shape[1] == 0
    new = merged.select(torch.arange(len(kept), len(merged)))
    ref = list(cells.values())
    ref_means = torch.stack([mu for mu, _, _ in ref])
    cov_new = _covariances(new)
    for i in range(len(new)):
        gap, j = (ref_means - new.means[i].double()).norm(dim=1).min(0)
        assert gap < 1e-5
        _, cov, o = ref[int(j)]
        torch.testing.assert_close(cov_new[i], cov, atol=1e-6, rtol=1e-3)
        assert abs(float(new.opacities[i]) - min(o, 0.999)) < 1e-4


def test_nothing_merges_at_a_voxel_below_every_gaussian():
    gmap = random_map(50, seed=1, size=0.05)
    assert len(merge_in_voxels(gmap, 1e-4)) == 50
    assert len(merge_in_voxels(gmap, 0.0)) == 50
    assert len(merge_in_voxels(gmap, float("inf"))) == 50


def test_a_finely_tiled_wall_merged_to_a_pixel_draws_the_same_depth():
    wall = wall_map(-1, 1, -1, 1, z=0.0, step=0.01)  # 40k Gaussians, 100 per pixel at the view below
    eye = torch.tensor([[0.0, 0.0, -3.0]])
    c2w = look_at(eye, torch.zeros(1, 3), torch.tensor([0.0, 1.0, 0.0]))
    K = intrinsics(60.0, 32, 24)[None]
    cams = PinholeCameras(c2w.float(), K, 32, 24)
    width = nearest_pixel_width(wall.means, cams)
    assert math.isclose(width, 3.0 / float(K[0, 0, 0]), rel_tol=1e-3)  # every centre at depth 3
    merged = merge_in_voxels(wall, width)
    assert len(merged) < len(wall) / 20
    size = torch.tensor([[32, 24]])
    full, coarse = (depth_buffers(m, c2w, K, size, 32).depth[0] for m in (wall, merged))
    drawn = torch.isfinite(full)
    assert drawn.float().mean() > 0.3
    # a merged voxel's outer half pixel is fainter: the wall's outline may shrink by a pixel, nothing more
    interior = torch.nn.functional.max_pool2d((~drawn).float()[None, None], 3, 1, 1)[0, 0] == 0
    assert interior.sum() > 0.6 * drawn.sum()
    assert torch.isfinite(coarse)[interior].all()
    assert not (torch.isfinite(coarse) & ~drawn).any()
    assert ((full - coarse).abs()[interior] < 0.01).all()
