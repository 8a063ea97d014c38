"""Training-camera coverage masks of ns-siren-finetune (siren_ns.finetune.coverage)."""

from __future__ import annotations

import json

import torch

from siren_ns.finetune.coverage import TrainingCameras, covered_pixels, seen_by, training_cameras
from siren_ns.geometry.sim3 import Sim3
from siren_ns.render import PinholeCameras, look_at
from siren_ns.render.cameras import OPENCV_TO_OPENGL

K = torch.tensor([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]], dtype=torch.float64)


def _one_camera(c2w):
    return TrainingCameras(c2w[None].double(), K[None], torch.tensor([[80.0, 60.0]], dtype=torch.float64))


def test_seen_by_is_in_front_and_inside_the_image():
    cams = _one_camera(torch.eye(4, dtype=torch.float64))  # at the origin looking down +z (OpenCV)
    pts = torch.tensor([[0.0, 0, 5], [0, 0, -5], [100, 0, 5], [3.9, 2.9, 5], [4.1, 0, 5]], dtype=torch.float64)
    # u = 50 x / z + 40 lies in [0, 80) for x/z in [-0.8, 0.8); v likewise for y/z in [-0.6, 0.6)
    assert seen_by(pts, cams).tolist() == [True, False, False, True, False]
    second = TrainingCameras(torch.stack((torch.eye(4, dtype=torch.float64), _flip())), K[None].repeat(2, 1, 1),
                             torch.tensor([[80.0, 60.0]] * 2, dtype=torch.float64))
    assert seen_by(pts, second).tolist() == [True, True, False, True, False]  # the second looks down −z


def _flip():
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    return c2w


def test_covered_pixels_of_a_render_beside_the_training_view():
    """A render of a wall at z = 5 from a camera shifted sideways: the part of the wall the training camera
    at the origin saw is covered, the rest not."""
    train = _one_camera(torch.eye(4, dtype=torch.float64))
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[0, 3] = 4.0  # half the training view's width at z = 5 (which spans x in [-4, 4))
    view = PinholeCameras(c2w[None].float(), K[None].float(), 80, 60)
    cov = covered_pixels(torch.full((60, 80), 5.0), view, train)
    x_world = 4.0 + (torch.arange(80, dtype=torch.float64) + 0.5 - 40) / 50 * 5
    torch.testing.assert_close(cov[30], x_world < 4.0)
    assert cov.all(0).sum() == (x_world < 4.0).sum()  # same for every row (the view spans y in [-3, 3))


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
