"""Real registration pairs (siren_ns/bench/fox_pairs.py), the fast parts: the split, the seeded Sim(3), the
datasets each part gets, the ground truth they imply, and the training settings. A ray-cast scene stands in
for the capture, so its surfaces are known; tests/test_fox_pairs_slow.py trains and registers a real pair."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from siren_ns.bench import fox_pairs as fp
from siren_ns.bench.raycast import RaycastSceneConfig, cameras, surface_distance, write_dataset
from siren_ns.geometry.sim3 import Sim3
from siren_ns.method import triangulate as tri

SCENE = RaycastSceneConfig(n_views=16, width=240, height=180)


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    """A stand-in for the fox capture: images/ and images_2/ with one shared intrinsics block."""
    return write_dataset(SCENE, tmp_path_factory.mktemp("capture") / "capture", downscales=(2,)).parent


def test_split_frames_along_the_sequence():
    assert fp.split_frames(50, 0) == (list(range(25)), list(range(25, 50)))
    a, b = fp.split_frames(50, 14)
    assert a == list(range(32)) and b == list(range(18, 50)) and len(set(a) & set(b)) == 14
    a, b = fp.split_frames(49, 3)
    assert len(set(a) & set(b)) == 3 and set(a) | set(b) == set(range(49))
    with pytest.raises(fp.FoxPairError, match="shared_frames must be in"):
        fp.split_frames(50, 47)


def test_random_sim3_is_seeded_with_the_asked_scale_and_translation():
    T = fp.random_sim3(3, 2.5, 40.0)
    assert T.s == 2.5 and T.t.norm().item() == pytest.approx(40.0)
    assert torch.linalg.det(T.R).item() == pytest.approx(1.0) and torch.allclose(T.R @ T.R.T, torch.eye(3, dtype=T.R.dtype))
    assert torch.equal(fp.random_sim3(3, 2.5, 40.0).R, T.R) and not torch.equal(fp.random_sim3(4, 2.5, 40.0).R, T.R)
    with pytest.raises(fp.FoxPairError, match="scale"):
        fp.random_sim3(0, 0.0, 1.0)


def _part_views(data: Path) -> tri.Views:
    """A part's dataset read back as triangulation input, from its own transforms.json."""
    meta = json.loads((data / "transforms.json").read_text())
    K = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1.0]])
    c2w = np.stack([np.array(f["transform_matrix"]) @ np.diag([1.0, -1, -1, 1]) for f in meta["frames"]])
    files = [data / "images" / Path(f["file_path"]).name for f in meta["frames"]]
    n = len(files)
    return tri.load_views(files, np.repeat(K[None], n, 0), [(meta["w"], meta["h"])] * n, c2w, None, 0)


def test_parts_and_their_ground_truth(capture, tmp_path):
    """The moved part's images are the capture's, its poses moved by T; points triangulated from it, mapped
    by the ground truth T⁻¹, lie on the scene's true surfaces (so T⁻¹ is right between the data frames)."""
    meta = fp.read_capture(capture)
    first, second = fp.split_frames(len(meta["frames"]), 4)
    T = fp.random_sim3(0, 2.5, 40.0)
    a = fp.write_part(capture, meta, first, None, tmp_path / "a", ("images_2", "images")).parent
    b = fp.write_part(capture, meta, second, T, tmp_path / "b", ("images_2", "images")).parent
    mb = json.loads((b / "transforms.json").read_text())
    assert len(mb["frames"]) == len(second) and mb["fl_x"] == meta["fl_x"] and "ply_file_path" not in mb
    for folder in ("images", "images_2"):
        link = b / folder / Path(mb["frames"][0]["file_path"]).name
        assert link.is_symlink() and link.resolve() == (capture / folder / link.name).resolve()
    # shared frames: the ground truth maps the moved camera centres back onto the original ones
    T_gt = T.inverse()
    for k, i in enumerate(second):
        if i in first:
            moved = torch.tensor(mb["frames"][k]["transform_matrix"], dtype=torch.float64)
            orig = torch.tensor(meta["frames"][i]["transform_matrix"], dtype=torch.float64)
            torch.testing.assert_close(T_gt.apply_to_poses(moved), orig)
    pts_b = tri.triangulate_views(_part_views(b), tri.TriangulationConfig()).points
    pts_a = tri.triangulate_views(_part_views(a), tri.TriangulationConfig()).points
    on_a = surface_distance(pts_a, SCENE)
    on_b = surface_distance(T_gt.apply(torch.from_numpy(pts_b)).numpy(), SCENE)
    assert len(pts_b) > 200 and np.median(on_b) < 0.01 and np.median(on_a) < 0.01
    assert np.median(surface_distance(pts_b, SCENE)) > 1.0  # unmapped, they are far from it


def test_bad_captures_are_named(tmp_path):
    with pytest.raises(fp.FoxPairError, match="nope/transforms.json: file does not exist"):
        fp.read_capture(tmp_path / "nope")
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": [{"file_path": "images/a.png"}]}))
    with pytest.raises(fp.FoxPairError, match="frame 0 lacks"):
        fp.read_capture(tmp_path)
    (tmp_path / "transforms.json").write_text("{")
    with pytest.raises(fp.FoxPairError, match="not readable JSON"):
        fp.read_capture(tmp_path)


def test_missing_image_of_a_part_is_named(capture, tmp_path):
    meta = fp.read_capture(capture)
    with pytest.raises(fp.FoxPairError, match="images_8/frame_00000.png: image file does not exist"):
        fp.write_part(capture, meta, [0, 1], None, tmp_path / "a", ("images_8",))


def test_training_settings_cpu_and_gpu(capture, tmp_path):
    cfg = fp.FoxPairConfig(capture=capture, steps=40, downscale=2, feature_cache=tmp_path / "cache")
    tc = fp.train_config(cfg, capture, tmp_path / "runs", "x")
    dm, dp, model = tc.pipeline.datamanager, tc.pipeline.datamanager.dataparser, tc.pipeline.model
    assert dm.triangulate_points and dm.scene_box_from_points and dm.triangulation.image_folder == "images"
    assert (dp.orientation_method, dp.center_method, dp.auto_scale_poses) == ("none", "none", False)
    assert dp.downscale_factor == 2 and dp.eval_mode == "all" and dm.encoder == "xfeat"
    assert model.warmup_length > tc.max_num_iterations and not model.random_init  # no densification
    assert tc.machine.device_type == "cpu" and tc.max_num_iterations == 40 and tc.experiment_name == "x"
    gpu = fp.gpu_preset(cfg)
    tg = fp.train_config(gpu, capture, tmp_path / "runs", "x")
    assert tg.machine.device_type == "cuda" and tg.pipeline.datamanager.dataparser.downscale_factor == 4
    assert tg.pipeline.model.warmup_length == 500 and tg.pipeline.model.refine_every == 100
    assert tg.pipeline.datamanager.dataparser.auto_scale_poses and tg.max_num_iterations == 5000


def test_estimate_in_data_frames_composes_the_runs_dataparser_transforms(tmp_path):
    """A .ply source has no dataparser transform: its model-frame estimate is composed with the runs'."""
    from siren_ns.geometry.frames import model_from_data

    runs = {}
    for name, scale, shift in (("src", 0.5, [1.0, 2.0, 3.0]), ("tgt", 2.0, [0.0, -1.0, 0.0])):
        d = tmp_path / name
        d.mkdir()
        M = [[0.0, -1.0, 0.0, shift[0]], [1.0, 0.0, 0.0, shift[1]], [0.0, 0.0, 1.0, shift[2]]]
        (d / "dataparser_transforms.json").write_text(json.dumps({"transform": M, "scale": scale}))
        runs[name] = d / "config.yml"
    pair = fp.FoxPair(root=tmp_path, target_config=runs["tgt"], source_config=runs["src"], source_plain_ply=None,
                      T_target_source=Sim3.identity(), info={})
    T_data = fp.random_sim3(1, 1.7, 3.0)
    T_ms = model_from_data(json.loads((tmp_path / "src" / "dataparser_transforms.json").read_text()))
    T_mt = model_from_data(json.loads((tmp_path / "tgt" / "dataparser_transforms.json").read_text()))
    T_model = T_mt @ T_data @ T_ms.inverse()
    got = fp.estimate_in_data_frames({"T_target_source": T_model.to_dict(), "T_target_source_data_frames": None}, pair)
    torch.testing.assert_close(got.matrix(), T_data.matrix(), atol=1e-9, rtol=1e-9)
    direct = fp.estimate_in_data_frames({"T_target_source": T_model.to_dict(),
                                         "T_target_source_data_frames": T_data.to_dict()}, pair)
    torch.testing.assert_close(direct.matrix(), T_data.matrix(), atol=1e-5, rtol=1e-6)
