"""The demo end to end, the synthetic scene generator and camera helpers."""

from __future__ import annotations

import json

import torch

from siren_ns.bench.synthetic import SceneConfig, make_scene
from siren_ns.demo import DemoConfig, main
from siren_ns.geometry import Sim3
from siren_ns.io.ply import read_ply
from siren_ns.render.cameras import look_at


def test_demo_writes_matching_renders_and_maps(tmp_path):
    cfg = DemoConfig(output_dir=tmp_path / "out", scene=SceneConfig(n_gaussians=3000), width=64, height=48, n_views=2)
    quality = main(cfg)
    assert quality > 40
    out = cfg.output_dir
    for name in ("before.png", "after.png", "scene.ply", "scene_moved.ply", "transform.json"):
        assert (out / name).is_file(), name
    T = Sim3.from_dict(json.loads((out / "transform.json").read_text())["T_moved_scene"])
    scene, moved = read_ply(out / "scene.ply"), read_ply(out / "scene_moved.ply")
    torch.testing.assert_close(moved.means.double(), T.apply(scene.means.double()), atol=1e-3, rtol=1e-5)


def test_scene_is_seeded_and_sane():
    a, b = make_scene(SceneConfig(seed=3, n_gaussians=2000)), make_scene(SceneConfig(seed=3, n_gaussians=2000))
    assert torch.equal(a.means, b.means) and torch.equal(a.sh_dc, b.sh_dc)
    c = make_scene(SceneConfig(seed=4, n_gaussians=2000))
    assert not torch.equal(a.means, c.means)
    assert a.finite_mask().all() and (a.means[:, 2] >= -1e-6).all()  # everything on or above the floor
    rgb = a.sh_dc * 0.28209479177387814 + 0.5
    assert rgb.min() >= 0 and rgb.max() <= 1


def test_look_at_points_the_optical_axis_and_keeps_up_up():
    eye = torch.tensor([[3.0, 0.0, 1.0]])
    target = torch.tensor([[0.0, 0.0, 1.0]])
    c2w = look_at(eye, target, torch.tensor([0.0, 0.0, 1.0]))[0]
    torch.testing.assert_close(c2w[:3, 2], torch.tensor([-1.0, 0.0, 0.0]))  # z forward
    assert c2w[2, 1] < -0.99  # image y (down) is world -z
    assert torch.det(c2w[:3, :3]) > 0.999
