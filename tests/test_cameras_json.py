"""Training cameras of plain map files from 3DGS's cameras.json (siren_ns.io.training_cameras)."""

from __future__ import annotations

import json

import torch

from siren_ns.io.training_cameras import map_training_cameras
from siren_ns.render import look_at

from conftest import write_cameras_json


def _cam_at(eye, at):
    return look_at(torch.tensor([eye], dtype=torch.float64), torch.tensor([at], dtype=torch.float64),
                   torch.tensor([0.0, 0, 1], dtype=torch.float64))


def test_a_3dgs_output_folders_cameras_are_the_maps_training_cameras(tmp_path):
    ply = tmp_path / "out" / "point_cloud" / "iteration_30000" / "point_cloud.ply"
    ply.parent.mkdir(parents=True)
    ply.write_bytes(b"")  # only its place matters here
    assert map_training_cameras(ply) == (None, "not a nerfstudio run, and no cameras.json beside it")
    c2w = torch.cat((_cam_at([3.0, 1.0, 0.5], [0.0, 0.0, 0.0]), _cam_at([-2.0, 0.0, 1.0], [0.0, 1.0, 0.0])))
    write_cameras_json(tmp_path / "out" / "cameras.json", c2w)
    cams, why = map_training_cameras(ply)
    assert why == "" and len(cams.c2w) == 2 and cams.size.tolist() == [[80.0, 60.0]] * 2
    torch.testing.assert_close(cams.c2w, c2w)
    # what camera 0 looks at projects to the image centre, a point above it higher in the image (smaller v)
    for point, above in (([0.0, 0.0, 0.0], False), ([0.0, 0.0, 0.3], True)):
        x = torch.linalg.inv(cams.c2w[0]) @ torch.tensor([*point, 1.0], dtype=torch.float64)
        u, v, w = cams.K[0] @ x[:3]
        assert w > 0 and abs(u / w - 40) < 1e-6
        assert (v / w < 30 - 1) if above else abs(v / w - 30) < 1e-6
    # a map copied with its cameras.json beside it
    flat = tmp_path / "flat" / "map.ply"
    write_cameras_json(flat.parent / "cameras.json", c2w[:1])
    assert len(map_training_cameras(flat)[0].c2w) == 1


def test_a_bad_cameras_json_is_named_and_the_map_has_no_cameras(tmp_path):
    ply = tmp_path / "map.ply"
    good = {"width": 80, "height": 60, "fx": 50, "fy": 50, "position": [0, 0, 0],
            "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}
    for doc, says in (("{", "not a readable JSON file"), ("[]", "non-empty list"),
                      ([good, {**good, "fx": "wide"}], "camera 1 lacks a numeric"),
                      ([{k: v for k, v in good.items() if k != "position"}], "camera 0 lacks"),
                      ([{**good, "rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}], "camera 0 needs a 3×3 rotation"),
                      ([{**good, "width": 0}], "positive width")):
        (tmp_path / "cameras.json").write_text(doc if isinstance(doc, str) else json.dumps(doc))
        cams, why = map_training_cameras(ply)
        assert cams is None and "unreadable" in why and str(tmp_path / "cameras.json") in why and says in why
