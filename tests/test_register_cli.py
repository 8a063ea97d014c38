"""ns-siren-register end to end on generated maps: outputs, several maps, refusals and bad input."""

import dataclasses
import hashlib
import json
import subprocess
import sys

import pytest
import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.bench.synthetic import with_background_shell
from siren_ns.cli.register import RegisterConfig, RegisterError, run
from siren_ns.geometry.metrics import rotation_error_deg
from siren_ns.geometry.sim3 import Sim3
from siren_ns.io import read_map, write_ply
from siren_ns.geometry.frames import in_data_frames, model_from_data
from siren_ns.registration.lift import LiftConfig, lift_features
from siren_ns.registration.pipeline import CoarseConfig


def _pair(seed=0, n=8_000, **kw):
    cfg = SUITES["easy"](seed)
    return make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=n), **kw))


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    root = tmp_path_factory.mktemp("maps")
    pair = _pair()
    write_ply(pair.target, root / "a.ply")
    write_ply(pair.source, root / "b.ply")
    return root, pair


def _cfg(out, **kw):
    return dataclasses.replace(RegisterConfig(output_dir=out, dataset_views=2, view_width=96, view_height=72), **kw)


def _semantic_cfg(out, **kw):
    """For tests of what happens around registration: the semantic route alone, coarse only, is enough and faster."""
    return _cfg(out, coarse=CoarseConfig(route="semantic"), fine=False, **kw)


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_two_maps_register_fuse_and_write_everything(maps, tmp_path):
    root, pair = maps
    before = _digest(root / "b.ply")
    (tmp_path / "gt.json").write_text(json.dumps({"matrix": pair.T_target_source.matrix().tolist()}))
    doc = run(_cfg(tmp_path / "out", source=root / "b.ply", target=root / "a.ply", gt_transform=tmp_path / "gt.json"))
    out = tmp_path / "out"
    saved = json.loads((out / "transform.json").read_text())
    assert saved["pairs"][0]["trusted"] and saved["method"] == "SIREN-R" and saved["encoder"] == "synthetic"
    fine = saved["pairs"][0]["fine"]
    assert saved["fine"] is True and fine["confirmed"] and fine["views"]["kept"] >= 2
    errors = saved["pairs"][0]["errors"]
    assert errors["coarse"]["RE_deg"] < 1.0 and errors["final"]["RE_deg"] < 1.0 and errors["final"]["TE_pct"] < 1.0
    assert "fine stage" in (out / "report.md").read_text()
    assert saved["pairs"][0]["route"] in saved["pairs"][0]["routes"]
    assert saved["pairs"][0]["support"]["depth_agreement"] > 0.5
    T = Sim3.from_dict(saved["T_target_source"])
    assert rotation_error_deg(T.R, pair.T_target_source.R) < 1.0
    assert torch.allclose(torch.tensor(saved["T_target_source"]["matrix"], dtype=torch.float64), T.matrix())
    assert saved["pairs"][0]["T_target_source_data_frames"] is None  # .ply maps have no data frame
    assert [{k: i[k] for k in ("path", "gaussians", "lifted")} for i in saved["inputs"]] == [
        {"path": str(root / "a.ply"), "gaussians": len(pair.target), "lifted": None},
        {"path": str(root / "b.ply"), "gaussians": len(pair.source), "lifted": None}]
    assert not any(i["content"]["cropped"] for i in saved["inputs"])
    fused = read_map(out / "fused.ply")
    dropped = doc["fused"]["duplicates_dropped"]
    assert 0 < dropped < len(pair.source)  # the overlap's duplicates (default dedupe radius)
    assert len(fused) == len(pair.source) + len(pair.target) - dropped and fused.features is not None
    assert not doc["fused"]["coverage"]["applied"]  # .ply maps carry no training cameras
    run_map = read_map(doc["fused"]["config"])
    assert len(run_map) == len(fused)
    assert (out / "report.md").read_text().count(".png") >= 3
    assert not list(out.glob(".siren-staging-*"))
    assert _digest(root / "b.ply") == before  # inputs untouched


def test_several_maps_each_registered_to_the_first(maps, tmp_path, monkeypatch):
    from siren_ns.registration import verify

    root, pair = maps
    T_c_b = Sim3.random(torch.Generator().manual_seed(5), scale_range=(0.5, 2.0), max_translation=30.0)
    write_ply(pair.source.transformed(T_c_b), tmp_path / "c.ply")
    rendered = []
    real = verify.seen_space
    monkeypatch.setattr(verify, "seen_space", lambda m, *a, **k: rendered.append(len(m)) or real(m, *a, **k))
    doc = run(_semantic_cfg(tmp_path / "out", maps=(root / "a.ply", root / "b.ply", tmp_path / "c.ply")))
    assert len(doc["pairs"]) == 2
    # the reference's free-space renders are made once: one per source, one for the reference
    assert len(rendered) == 3 and all("free_space_violations" in p["support"] for p in doc["pairs"])
    T_ab = Sim3.from_dict(doc["pairs"][0]["T_target_source"])
    T_ac = Sim3.from_dict(doc["pairs"][1]["T_target_source"])
    assert rotation_error_deg(T_ab.R, pair.T_target_source.R) < 1.0
    assert rotation_error_deg(T_ac.R, (pair.T_target_source @ T_c_b.inverse()).R) < 1.0
    assert doc["fused"]["gaussians"] == len(pair.target) + 2 * len(pair.source) - doc["fused"]["duplicates_dropped"]


def test_disjoint_maps_are_refused_and_nothing_is_written(tmp_path):
    pair = _pair(seed=0, overlap=0.0)
    write_ply(pair.target, tmp_path / "a.ply")
    write_ply(pair.source, tmp_path / "b.ply")
    out = tmp_path / "out"
    with pytest.raises(RegisterError, match="not trusted") as e:
        run(_cfg(out, source=tmp_path / "b.ply", target=tmp_path / "a.ply"))
    assert e.value.code.startswith("ns-siren-register:")
    assert not out.exists() or not any(out.iterdir())
    forced = run(_cfg(out, source=tmp_path / "b.ply", target=tmp_path / "a.ply", force=True))
    assert forced["pairs"][0]["trusted"] is False and (out / "fused.ply").is_file()


def test_bad_inputs_are_named_and_refused(maps, tmp_path):
    root, _ = maps
    out = tmp_path / "out"
    with pytest.raises(RegisterError, match="missing.ply"):
        run(_cfg(out, source=tmp_path / "missing.ply", target=root / "a.ply"))
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nend_header\n\x00\x01")
    digest = _digest(broken)
    with pytest.raises(RegisterError, match="broken.ply"):
        run(_cfg(out, source=broken, target=root / "a.ply"))
    assert _digest(broken) == digest
    with pytest.raises(RegisterError, match="--source and --target"):
        run(_cfg(out, source=root / "b.ply"))
    (tmp_path / "gt.json").write_text('{"matrix": [[1, 0], [0, 1]]}')
    with pytest.raises(RegisterError, match="gt.json: not a ground-truth transform"):
        run(_cfg(out, source=root / "b.ply", target=root / "a.ply", gt_transform=tmp_path / "gt.json"))
    with pytest.raises(RegisterError, match="text tower"):
        run(_cfg(out, source=root / "b.ply", target=root / "a.ply", queries=("chair",)))
    if not torch.cuda.is_available():
        with pytest.raises(RegisterError, match="--device cuda, but CUDA is not available"):
            run(_cfg(out, source=root / "b.ply", target=root / "a.ply", device="cuda"))
    for device in ("nonsense", "CUDA"):
        with pytest.raises(RegisterError, match="is not a torch device"):
            run(_cfg(out, source=root / "b.ply", target=root / "a.ply", device=device))
    with pytest.raises(RegisterError, match="--view-width, --view-height and --dataset-views must be at least 1"):
        run(_cfg(out, source=root / "b.ply", target=root / "a.ply", view_width=0))
    assert not out.exists() or not any(out.iterdir())


def test_output_dirs_that_cannot_be_made_or_would_overwrite_an_input_are_refused_first(maps, tmp_path):
    root, _ = maps
    afile = tmp_path / "afile.txt"
    afile.write_text("not a folder")
    for out in (afile, afile / "sub"):
        with pytest.raises(RegisterError, match="is a file"):
            run(_cfg(out, source=root / "b.ply", target=root / "a.ply"))
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    (inputs / "fused.ply").write_bytes((root / "b.ply").read_bytes())
    digest = _digest(inputs / "fused.ply")
    with pytest.raises(RegisterError, match="would write its fused.ply over this input"):
        run(_cfg(inputs, source=inputs / "fused.ply", target=root / "a.ply"))
    assert _digest(inputs / "fused.ply") == digest and sorted(f.name for f in inputs.iterdir()) == ["fused.ply"]


def test_lifting_gives_plain_maps_unit_features_from_rendered_views():
    pair = _pair(seed=1, n=4000)
    plain = dataclasses.replace(pair.source, features=None, encoder=None)
    lifted = lift_features(plain, LiftConfig(outside_views=4, inside_views=1, width=96, height=72))
    assert lifted.encoder == "xfeat" and lifted.features.shape == (len(plain), 64)
    assert torch.allclose(lifted.features.float().norm(dim=-1), torch.ones(len(plain)), atol=1e-2)
    assert lifted.extra["lifted"]["views"] == 5 and lifted.extra["lifted"]["seen_fraction"] > 0.2
    assert torch.equal(lifted.means, plain.means)


def test_transform_in_data_frames_undoes_both_dataparser_transforms():
    g = torch.Generator().manual_seed(3)
    T_model_data = {}
    extras = []
    for _ in range(2):
        T = Sim3.random(g)
        M = torch.cat((T.R, T.t[:, None] / 1.0), 1)
        dp = {"transform": M.tolist(), "scale": 0.37}
        extras.append({"dataparser_transforms": dp})
        T_model_data[len(T_model_data)] = model_from_data(dp)
    x = torch.randn(10, 3, dtype=torch.float64)
    assert torch.allclose(T_model_data[0].apply(x), 0.37 * (x @ torch.tensor(extras[0]["dataparser_transforms"]["transform"])[:, :3].T.double()
                                                          + torch.tensor(extras[0]["dataparser_transforms"]["transform"])[:, 3].double()))
    T_model = Sim3.random(g)
    T_data = in_data_frames(T_model, extras[0], extras[1])  # source run 0, target run 1
    x_src_data = torch.randn(5, 3, dtype=torch.float64)
    via_models = T_model_data[1].inverse().apply(T_model.apply(T_model_data[0].apply(x_src_data)))
    assert torch.allclose(T_data.apply(x_src_data), via_models, atol=1e-9)
    assert in_data_frames(T_model, {}, extras[1]) is None


def test_command_is_installed_with_help():
    exe = [sys.executable, "-m", "siren_ns.cli.register", "--help"]
    res = subprocess.run(exe, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "--output-dir" in res.stdout and "--coarse.covariance-weight" in res.stdout
    assert "--coarse.route" in res.stdout and "--drop-invalid" in res.stdout


def test_nerfstudio_runs_as_inputs_report_data_frames_too(maps, tmp_path):
    from siren_ns.method.run_format import write_nerfstudio_run

    _, pair = maps
    a = write_nerfstudio_run(pair.target, tmp_path / "runs", "robot_a", n_views=2, width=64, height=48)
    b = write_nerfstudio_run(pair.source, tmp_path / "runs", "robot_b", n_views=2, width=64, height=48)
    T_model_data = Sim3.random(torch.Generator().manual_seed(9))  # as if b's dataparser had moved its data
    M = torch.cat((T_model_data.R, (T_model_data.t / T_model_data.s)[:, None]), 1)
    (b.parent / "dataparser_transforms.json").write_text(json.dumps({"transform": M.tolist(), "scale": T_model_data.s}))
    (a.parent / "dataparser_transforms.json").write_text(json.dumps({"transform": torch.eye(4)[:3].tolist(), "scale": 1.0}))
    doc = run(_semantic_cfg(tmp_path / "out", source=b.parent, target=a))
    p = doc["pairs"][0]
    T = Sim3.from_dict(p["T_target_source"])
    T_data = Sim3.from_dict(p["T_target_source_data_frames"])
    x = torch.randn(4, 3, dtype=torch.float64)
    assert torch.allclose(T_data.apply(x), T.apply(T_model_data.apply(x)), atol=1e-6 * (1 + T.t.norm().item()))
    assert rotation_error_deg(T.R, pair.T_target_source.R) < 1.0
    coverage = doc["fused"]["coverage"]  # each run's dataset views are its training cameras
    assert coverage["applied"] and coverage["cameras"] == {str(a): 2, str(b.parent): 2}
    kept = len(pair.target) + len(pair.source) - sum(coverage["dropped"].values()) - doc["fused"]["duplicates_dropped"]
    assert doc["fused"]["gaussians"] == kept


def test_3dgs_output_folders_bring_their_cameras_to_the_fusion(maps, tmp_path):
    from siren_ns.render.cameras import orbit_cameras

    from conftest import write_cameras_json

    _, pair = maps
    paths = {}
    for name, gmap, n in (("a", pair.target, 3), ("b", pair.source, 2)):
        ply = tmp_path / name / "point_cloud" / "iteration_7000" / "point_cloud.ply"
        write_ply(gmap, ply)
        radius = 2.5 * float(gmap.means.std(0).norm())
        write_cameras_json(tmp_path / name / "cameras.json", orbit_cameras(gmap.means.mean(0), radius, n, 80, 60).c2w)
        paths[name] = ply
    doc = run(_semantic_cfg(tmp_path / "out", source=paths["b"], target=paths["a"]))
    coverage = doc["fused"]["coverage"]
    assert coverage["applied"] and coverage["cameras"] == {str(paths["a"]): 3, str(paths["b"]): 2}
    assert sum(coverage["dropped"].values()) > 0


def _degenerate_inputs(pair, tmp_path):
    """Inputs that once ended in tracebacks deep inside: each must end in a one-line refusal (or a result)."""
    one = pair.target.select(torch.tensor([0]))
    point = dataclasses.replace(pair.target.select(torch.arange(50)), means=torch.zeros(50, 3))
    faint = dataclasses.replace(pair.target, opacity_logits=torch.full_like(pair.target.opacity_logits, -6.0))
    same = dataclasses.replace(pair.target, features=torch.ones_like(pair.target.features))
    flat_means = pair.target.means.clone()
    flat_means[:, 2] = 0.0
    coplanar = dataclasses.replace(pair.target, means=flat_means)
    cases = {"one.ply": one, "point.ply": point, "faint.ply": faint, "same.ply": same, "coplanar.ply": coplanar}
    for name, m in cases.items():
        write_ply(m, tmp_path / name)
    return cases


def test_degenerate_maps_end_in_a_one_line_refusal(tmp_path):
    pair = _pair(seed=2, n=3000)
    _degenerate_inputs(pair, tmp_path)
    write_ply(pair.target, tmp_path / "a.ply")
    for name, pattern in (("one.ply", "1 usable Gaussian"), ("point.ply", "at one point"),
                          ("faint.ply", "opacity")):
        with pytest.raises(RegisterError, match=pattern) as e:
            run(_cfg(tmp_path / "out", source=tmp_path / name, target=tmp_path / "a.ply", fine=False))
        assert "\n" not in str(e.value.code)
    for name in ("same.ply", "coplanar.ply"):  # no useful features / a flat map: a result or a refusal
        try:
            run(_cfg(tmp_path / "out", source=tmp_path / name, target=tmp_path / "a.ply", fine=False))
        except RegisterError as e:
            assert "\n" not in str(e.code)


def test_command_line_refusals_exit_1_without_a_traceback(maps, tmp_path):
    root, pair = maps
    _degenerate_inputs(pair, tmp_path)
    exe = [sys.executable, "-m", "siren_ns.cli.register", "--source", str(tmp_path / "one.ply"),
           "--target", str(root / "a.ply"), "--output-dir", str(tmp_path / "out")]
    res = subprocess.run(exe, capture_output=True, text=True, timeout=300)
    assert res.returncode == 1 and "Traceback" not in res.stderr and "one.ply" in res.stderr


def test_drop_invalid_drops_nan_gaussians(maps, tmp_path):
    root, pair = maps
    bad = pair.source.means.clone()
    bad[:5] = float("nan")
    write_ply(dataclasses.replace(pair.source, means=bad), tmp_path / "nan.ply")
    with pytest.raises(RegisterError, match="--drop-invalid"):
        run(_cfg(tmp_path / "out", source=tmp_path / "nan.ply", target=root / "a.ply", fine=False))
    doc = run(_semantic_cfg(tmp_path / "out", source=tmp_path / "nan.ply", target=root / "a.ply", drop_invalid=True))
    assert doc["pairs"][0]["trusted"]
    assert doc["fused"]["gaussians"] == len(pair.target) + len(pair.source) - 5 - doc["fused"]["duplicates_dropped"]


def test_in_model_frames_undoes_in_data_frames():
    from siren_ns.geometry.frames import in_model_frames

    g = torch.Generator().manual_seed(4)
    extras = [{"dataparser_transforms": {"transform": torch.cat((Sim3.random(g).R, torch.randn(3, 1, generator=g,
               dtype=torch.float64)), 1).tolist(), "scale": 0.3}} for _ in range(2)]
    T = Sim3.random(g)
    back = in_model_frames(in_data_frames(T, extras[0], extras[1]), extras[0], extras[1])
    assert torch.allclose(back.matrix(), T.matrix(), atol=1e-9)
    assert in_model_frames(T, {}, extras[1]) is None


def test_maps_whose_encoder_cannot_run_here_are_lifted_with_the_lift_encoder(maps, tmp_path, monkeypatch):
    """Both maps carry features of an encoder whose weights are missing (CLIP, offline) but of two widths:
    they are lifted with --lift.encoder rather than refused."""
    from siren_ns.cli.register import _with_features
    from rich.console import Console

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))  # no cached weights
    _, pair = maps
    a = dataclasses.replace(pair.target, encoder="openclip")
    b = dataclasses.replace(pair.source, encoder="openclip", features=pair.source.features[:, :32])
    console = Console(record=True, width=200)
    lifted = _with_features([a, b], _cfg(tmp_path, lift=LiftConfig(outside_views=3, inside_views=1, rotations=1)),
                            console)
    assert all(m.encoder == "xfeat" and m.features.shape[1] == lifted[0].features.shape[1] for m in lifted)
    text = console.export_text()
    assert "encoder 'openclip' cannot run here" in text and "(it has 'openclip' features)" in text


def test_maps_with_a_background_shell_register_by_their_content_and_fuse_whole(maps, tmp_path):
    root, pair = maps
    a, b = with_background_shell(pair.target, len(pair.target), seed=1), with_background_shell(pair.source, len(pair.source), seed=2)
    write_ply(a, tmp_path / "a.ply")
    write_ply(b, tmp_path / "b.ply")
    (tmp_path / "gt.json").write_text(json.dumps({"matrix": pair.T_target_source.matrix().tolist()}))
    doc = run(_semantic_cfg(tmp_path / "out", source=tmp_path / "b.ply", target=tmp_path / "a.ply",
                            gt_transform=tmp_path / "gt.json"))
    assert doc["pairs"][0]["trusted"] and doc["pairs"][0]["errors"]["final"]["RE_deg"] < 1.0
    content = [i["content"] for i in doc["inputs"]]
    assert all(c["cropped"] for c in content)
    assert [c["of"] for c in content] == [len(a), len(b)] and content[0]["kept"] <= len(pair.target)
    assert doc["pairs"][0]["counts"]["gaussians"] == {"source": content[1]["kept"], "target": content[0]["kept"]}
    fused = read_map(tmp_path / "out" / "fused.ply")
    assert len(fused) == len(a) + len(b) - doc["fused"]["duplicates_dropped"]  # the shells are fused too


def test_writing_the_run_prints_no_deprecation_of_nerfstudios_imports():
    # nerfstudio's camera_utils uses torch.jit.script, deprecated by torch: ns-siren-register printed the warning.
    code = "import siren_ns.method.run_format, siren_ns.method.config"
    done = subprocess.run([sys.executable, "-W", "error::FutureWarning", "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
