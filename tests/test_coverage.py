"""Training cameras of a run, and the coverage masks of ns-siren-finetune (siren_ns.finetune.coverage)."""

from __future__ import annotations

import json

import torch

from siren_ns.finetune.coverage import best_seen_pixels
from siren_ns.geometry.sim3 import Sim3
from siren_ns.io.training_cameras import training_cameras
from siren_ns.render import PinholeCameras, look_at
from siren_ns.render.cameras import OPENCV_TO_OPENGL
from siren_ns.render.visibility import DepthBuffers

K = torch.tensor([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]], dtype=torch.float64)


def _wall_buffers(*xs):
    """Depth buffers of cameras at (x, 0, 0) looking down +z at a wall at z = 5 (each sees x' in [x-4, x+4))."""
    c2w = torch.eye(4, dtype=torch.float64).repeat(len(xs), 1, 1)
    c2w[:, 0, 3] = torch.tensor(xs, dtype=torch.float64)
    return DepthBuffers(c2w, K.repeat(len(xs), 1, 1), [torch.full((60, 80), 5.0) for _ in xs])


def test_a_view_supervises_where_its_submap_saw_the_surface_at_least_as_often_as_the_others():
    """A render of the wall from a camera at x = 4: its submap's one training camera at the origin saw the
    left half of it (x < 4); another submap's cameras compete for that half."""
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[0, 3] = 4.0
    view = PinholeCameras(c2w[None].float(), K[None].float(), 80, 60)
    depth = torch.full((60, 80), 5.0)
    x_world = 4.0 + (torch.arange(80, dtype=torch.float64) + 0.5 - 40) / 50 * 5
    own = _wall_buffers(0.0)
    alone = best_seen_pixels(depth, view, own, [], 0.1)
    torch.testing.assert_close(alone[30], x_world < 4.0)
    assert alone.all(0).sum() == (x_world < 4.0).sum()  # same for every row (the view spans y in [-3, 3))
    same = Sim3.identity()
    assert torch.equal(best_seen_pixels(depth, view, own, [(same, _wall_buffers(8.0))], 0.1), alone)  # no rival
    assert torch.equal(best_seen_pixels(depth, view, own, [(same, _wall_buffers(0.0))], 0.1), alone)  # a tie
    assert not best_seen_pixels(depth, view, own, [(same, _wall_buffers(0.0, 0.5))], 0.1).any()  # seen twice there
    # the rival submap's frame is scaled and moved: its cameras, moved alike, see the same
    T = Sim3(2.0, torch.eye(3, dtype=torch.float64), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    moved = _wall_buffers(0.0, 0.5)
    moved = DepthBuffers(T.apply_to_poses(moved.c2w), moved.K, [d * 2 for d in moved.depth])
    assert not best_seen_pixels(depth, view, own, [(T, moved)], 0.1).any()


def test_training_cameras_of_a_run_in_its_model_frame(tmp_path, monkeypatch):
    data = tmp_path / "project" / "data"
    data.mkdir(parents=True)
    eye = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    c2w = look_at(eye, torch.zeros(3, dtype=torch.float64), torch.tensor([0, 0, 1.0], dtype=torch.float64))
    frames = [{"file_path": "images/a.png", "transform_matrix": (c2w @ OPENCV_TO_OPENGL).tolist()}]
    (data / "transforms.json").write_text(json.dumps({"fl_x": 50, "fl_y": 50, "cx": 40, "cy": 30, "w": 80, "h": 60,
                                                      "frames": frames}))
    run = tmp_path / "project" / "outputs" / "x" / "semantic-splatfacto" / "t"
    run.mkdir(parents=True)
    (run / "config.yml").write_text("method_name: semantic-splatfacto\ndata: data\n")
    M = torch.eye(4, dtype=torch.float64)[:3]
    M[:, 3] = torch.tensor([0.5, 0, 0])
    (run / "dataparser_transforms.json").write_text(json.dumps({"transform": M.tolist(), "scale": 2.0}))
    monkeypatch.chdir(tmp_path)  # the data path is relative to the project, found above the run
    cams = training_cameras(run / "config.yml")
    T = Sim3(2.0, torch.eye(3, dtype=torch.float64), torch.tensor([1.0, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(cams.c2w[0], T.apply_to_poses(c2w))
    assert cams.size.tolist() == [[80.0, 60.0]] and cams.K[0, 0, 2].item() == 40
    (run / "config.yml").write_text("method_name: semantic-splatfacto\ndata: elsewhere\n")
    assert training_cameras(run / "config.yml") is None


def test_each_submaps_views_are_masked_to_the_places_its_cameras_saw_best(tmp_path):
    """Two submaps of one scene of two patches: robot 0's cameras looked at the left patch three times and at the
    right one once, robot 1's (whose map is in its own, scaled and moved frame) the other way round. A view of
    each submap that sees both patches supervises only the patch its robot saw more often."""
    import cv2

    from siren_ns.finetune.dataset import SubmapViews, write_finetune_dataset
    from siren_ns.gaussians import GaussianMap
    from siren_ns.render.visibility import depth_buffers

    from conftest import wall_map

    scene = GaussianMap.concat([wall_map(-4.5, -2.5, -1, 1, 6.0), wall_map(2.5, 4.5, -1, 1, 6.0)])
    up = torch.tensor([0.0, 1, 0], dtype=torch.float64)

    def cams_at(x, n):
        eyes = torch.tensor([[x + dx, 0.0, 0.0] for dx in (-0.5, 0.0, 0.5)[:n]], dtype=torch.float64)
        return look_at(eyes, torch.tensor([[x, 0.0, 6.0]], dtype=torch.float64).expand(n, 3), up)

    T_1_fused = Sim3(0.5, torch.linalg.matrix_exp(torch.tensor([[0, -0.3, 0.2], [0.3, 0, -0.1], [-0.2, 0.1, 0]],
                                                                  dtype=torch.float64)),
                     torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    sizes = torch.tensor([[80.0, 60.0]] * 4, dtype=torch.float64)
    map1 = scene.transformed(T_1_fused)
    buffers = [depth_buffers(scene, torch.cat((cams_at(-3.5, 3), cams_at(3.5, 1))), K.repeat(4, 1, 1), sizes),
               depth_buffers(map1, T_1_fused.apply_to_poses(torch.cat((cams_at(3.5, 3), cams_at(-3.5, 1)))),
                             K.repeat(4, 1, 1), sizes)]
    view = look_at(torch.tensor([[0.0, 0, -3]], dtype=torch.float64), torch.tensor([[0.0, 0, 6]], dtype=torch.float64),
                   up)  # both patches in sight
    subs = [SubmapViews(0, scene, Sim3.identity(), PinholeCameras(view.float(), K[None].float(), 80, 60), buffers[0]),
            SubmapViews(1, map1, T_1_fused.inverse(),
                        PinholeCameras(T_1_fused.apply_to_poses(view).float(), K[None].float(), 80, 60), buffers[1])]
    write_finetune_dataset(subs, tmp_path)
    # the patches' centres in the view's pixels
    local = (torch.tensor([[-3.5, 0, 6], [3.5, 0, 6]], dtype=torch.float64) - view[0, :3, 3]) @ view[0, :3, :3]
    uv = (local @ K.T)[:, :2] / local[:, 2:]
    (u_left, v_left), (u_right, v_right) = uv.round().long().tolist()
    for k, (own_u, other_u) in enumerate(((u_left, u_right), (u_right, u_left))):
        mask = cv2.imread(str(tmp_path / "masks" / f"s{k}_0000.png"), cv2.IMREAD_GRAYSCALE)
        assert (mask[v_left - 2:v_left + 3, own_u - 3:own_u + 4] == 255).all()
        assert (mask[v_left - 2:v_left + 3, other_u - 3:other_u + 4] == 0).all()
