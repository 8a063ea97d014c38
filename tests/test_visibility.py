"""Depth-tested visibility (siren_ns.render.visibility) and the fusion's coverage rule (fuse.best_seen)."""

from __future__ import annotations

import torch

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.fuse import best_seen
from siren_ns.render.cameras import look_at
from siren_ns.render.visibility import DepthBuffers, depth_buffers, views_seeing

from conftest import wall_map

K = torch.tensor([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]], dtype=torch.float64)
SIZE = torch.tensor([[80.0, 60.0]], dtype=torch.float64)


def _reference_views_seeing(points, buffers: DepthBuffers, tolerance):
    """Point by point, camera by camera."""
    out = []
    for p in points.double():
        n = 0
        for i, depth in enumerate(buffers.depth):
            local = buffers.c2w[i, :3, :3].T @ (p - buffers.c2w[i, :3, 3])
            if local[2] <= 0:
                continue
            u, v = (buffers.K[i] @ local)[:2] / local[2]
            h, w = depth.shape
            if 0 <= u < w and 0 <= v < h and local[2] <= depth[int(v), int(u)] * (1 + tolerance):
                n += 1
        out.append(n)
    return torch.tensor(out)


def test_a_wall_hides_what_lies_behind_it_from_one_side_only():
    wall = wall_map(-6, 6, -5, 5, 5.0)
    front = torch.eye(4, dtype=torch.float64)  # at the origin, looking down +z
    back = look_at(torch.tensor([[0.0, 0, 10]], dtype=torch.float64), torch.tensor([[0.0, 0, 5]], dtype=torch.float64),
                   torch.tensor([0.0, 1, 0], dtype=torch.float64))[0]  # looking back down −z
    buffers = depth_buffers(wall, torch.stack((front, back)), K.repeat(2, 1, 1), SIZE.repeat(2, 1))
    assert abs(buffers.depth[0][30, 40] - 5) < 0.05 and abs(buffers.depth[1][30, 40] - 5) < 0.05
    # the front camera's side of the wall, on it, a little and well behind it, behind the front camera, outside
    pts = torch.tensor([[0.0, 0, 3], [0, 0, 5.2], [0, 0, 6], [0, 0, 8], [0, 0, -1], [30, 0, 5]])
    assert views_seeing(pts, buffers, 0.1).tolist() == [1, 2, 1, 1, 0, 0]
    g = torch.Generator().manual_seed(0)
    rand = torch.rand(300, 3, generator=g) * torch.tensor([12.0, 10, 12]) - torch.tensor([6.0, 5, 1])
    assert torch.equal(views_seeing(rand, buffers, 0.1), _reference_views_seeing(rand, buffers, 0.1))


def test_each_place_is_kept_from_the_map_whose_cameras_saw_it():
    # Two patches of one scene; robot 0 looked at the left one, robot 1 at the right one, and each map also
    # holds a copy of the other's patch. Map 1 is given in its own frame (scaled, turned, moved).
    left, right = wall_map(-4.5, -2.5, -1, 1, 6.0), wall_map(2.5, 4.5, -1, 1, 6.0)
    up = torch.tensor([0.0, 1, 0], dtype=torch.float64)

    def cams_at(x):
        eyes = torch.tensor([[x + dx, 0.0, 0.0] for dx in (-0.5, 0.0, 0.5)], dtype=torch.float64)
        return look_at(eyes, torch.tensor([[x, 0.0, 6.0]], dtype=torch.float64).expand(3, 3), up)

    T_1_ref = Sim3(0.5, torch.linalg.matrix_exp(torch.tensor([[0, -0.3, 0.2], [0.3, 0, -0.1], [-0.2, 0.1, 0]],
                                                                dtype=torch.float64)),
                   torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    map0 = GaussianMap.concat([left, right])
    map1 = GaussianMap.concat([left, right]).transformed(T_1_ref)
    b0 = depth_buffers(map0, cams_at(-3.5), K.repeat(3, 1, 1), SIZE.repeat(3, 1))
    b1 = depth_buffers(map1, T_1_ref.apply_to_poses(cams_at(3.5)), K.repeat(3, 1, 1), SIZE.repeat(3, 1))
    keep0, keep1 = best_seen([map0, map1], [Sim3.identity(), T_1_ref.inverse()], [b0, b1], 0.1)
    n = len(left)
    assert keep0[:n].all() and not keep0[n:].any()  # map 0 keeps its left patch, drops its right
    assert keep1[n:].all() and not keep1[:n].any()
    # a map without cameras keeps everything and claims nothing
    keep0, keep1 = best_seen([map0, map1], [Sim3.identity(), T_1_ref.inverse()], [b0, None], 0.1)
    assert keep0.all() and keep1.all()
