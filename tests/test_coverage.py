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
