"""The demo end to end, the synthetic scene generator and camera helpers."""

from __future__ import annotations

import dataclasses
import json

import torch

from siren_ns.bench.synthetic import SceneConfig, make_scene
from siren_ns.cli.register import RegisterConfig
from siren_ns.demo import DemoConfig, demo_pair, main
from siren_ns.render.cameras import look_at


def test_demo_registers_and_fuses_two_maps(tmp_path):
    pair = dataclasses.replace(demo_pair(), scene=dataclasses.replace(demo_pair().scene, n_gaussians=12_000))
    reg = dataclasses.replace(RegisterConfig(), dataset_views=2, view_width=96, view_height=72)
    errors = main(DemoConfig(output_dir=tmp_path / "out", pair=pair, register=reg))
    assert errors["RE_deg"] < 1.0 and errors["TE_pct"] < 1.0 and errors["SE_pct"] < 2.0
    out = tmp_path / "out"
    for name in ("inputs/robot_a.ply", "inputs/robot_b.ply", "ground_truth.json", "fused/transform.json",
                 "fused/report.md", "fused/fused.ply", "fused/pair1_after.png"):
        assert (out / name).is_file(), name
    assert json.loads((out / "ground_truth.json").read_text())["errors"] == errors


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
