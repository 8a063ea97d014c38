"""ns-siren-finetune end to end on generated maps: registration, views rendered from each submap with poses in
the fused frame, training continued through nerfstudio's Trainer, and refusals before any training."""

import dataclasses
import hashlib
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.cli.finetune import FinetuneConfig, FinetuneError, run
from siren_ns.cli.register import RegisterConfig, run as register
from siren_ns.finetune.views import ViewPlanConfig, plan_submap_views
from siren_ns.geometry.sim3 import Sim3
from siren_ns.images import psnr
from siren_ns.io import read_map, write_ply
from siren_ns.io.fused_record import read_fused_record
from siren_ns.io.nerfstudio_run import read_run_config
from siren_ns.registration.pipeline import CoarseConfig
from siren_ns.render import PinholeCameras, render_map
from siren_ns.render.cameras import OPENCV_TO_OPENGL

BIN = Path(sys.executable).parent
VIEWS = ViewPlanConfig(orbit=3, random=3, width=64, height=48)


def _digests(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    root = tmp_path_factory.mktemp("finetune")
    cfg = SUITES["easy"](0)
    pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=4000)))
    write_ply(pair.target, root / "a.ply")
    write_ply(pair.source, root / "b.ply")
    doc = register(RegisterConfig(source=root / "b.ply", target=root / "a.ply", output_dir=root / "reg", fine=False,
                                  coarse=CoarseConfig(route="semantic"), dataset_views=2, view_width=64, view_height=48))
    config = Path(doc["fused"]["config"])
    return root, doc, config, _digests(config.parent)


@pytest.fixture(scope="module")
def finetuned(fused):
    root, _, config, _ = fused
    return run(FinetuneConfig(load_config=config, output_dir=root / "ft", iterations=20, views=VIEWS, device="cpu"))


def _cfg(config, out, **kw):
    return FinetuneConfig(load_config=config, output_dir=out, iterations=2, views=VIEWS, device="cpu", **kw)


def test_registration_records_the_submaps_and_their_transforms(fused):
    root, doc, config, _ = fused
    rec = json.loads((config.parent / "siren_fused.json").read_text())
    assert doc["fused"]["record"] == str(config.parent / "siren_fused.json")
    assert [s["path"] for s in rec["submaps"]] == [str((root / "a.ply").resolve()), str((root / "b.ply").resolve())]
    assert rec["reference"] == 0 and rec["submaps"][0]["T_fused_submap"]["scale"] == 1.0
    assert rec["submaps"][1]["T_fused_submap"] == doc["pairs"][0]["T_target_source"]
    assert [s["gaussians"] for s in rec["submaps"]] == [len(read_map(root / "a.ply")), len(read_map(root / "b.ply"))]


def test_runs_fused_before_the_record_existed_are_found_through_transform_json(fused):
    _, _, config, _ = fused
    record = read_fused_record(config)
    hidden = config.parent / "siren_fused.json.hidden"
    (config.parent / "siren_fused.json").rename(hidden)
    try:
        old = read_fused_record(config)
    finally:
        hidden.rename(config.parent / "siren_fused.json")
    assert old.path is None and [s.path for s in old.submaps] == [s.path for s in record.submaps]
    assert torch.allclose(old.submaps[1].T_fused_submap.matrix(), record.submaps[1].T_fused_submap.matrix())


def test_finetuned_run_reads_and_continues_the_fused_checkpoint(fused, finetuned):
    _, _, config, before = fused
    fused_map, tuned = read_map(config), read_map(finetuned.config)
    assert finetuned.step == 20 and tuned.extra["step"] == 20  # the fused checkpoint is step 0
    assert (finetuned.config.parent / "nerfstudio_models" / "step-000000020.ckpt").is_file()
    assert tuned.extra["method_name"] == "semantic-splatfacto" and tuned.encoder == fused_map.encoder
    assert tuned.features is not None and tuned.features.shape == (len(tuned), fused_map.features.shape[1])
    assert not torch.equal(tuned.means, fused_map.means)  # trained
    history = json.loads((finetuned.config.parent / "siren_fused.json").read_text())["history"]
    assert history[0]["finetuned_from"] == str(config.resolve()) and history[0]["step"] == 0
    assert _digests(config.parent) == before  # the fused run is untouched
    saved = read_run_config(finetuned.config)  # the maps' encoder ('synthetic') cannot run: no features were made
    assert saved["pipeline"]["datamanager"]["semantic_targets"] is False and saved["load_checkpoint"]


def test_dataset_has_views_of_each_submap_with_poses_in_the_fused_frame(fused, finetuned):
    root, doc, _, _ = fused
    data = finetuned.dataset.parent
    frames = json.loads(finetuned.dataset.read_text())["frames"]
    assert {f["siren"]["submap"] for f in frames} == {0, 1}
    assert finetuned.views[0] + finetuned.views[1] == len(frames) and finetuned.views[1] >= 3
    for f in frames:
        assert (data / f["file_path"]).is_file() and (data / f["mask_path"]).is_file()
        assert (data / f["depth_file_path"]).is_file()

    T = Sim3.from_dict(doc["pairs"][0]["T_target_source"])  # submap b -> fused (a's frame), scaled
    assert abs(T.s - 1) > 0.1
    sub = read_map(root / "b.ply")
    f = next(f for f in frames if f["siren"]["submap"] == 1)
    c2w_sub = plan_submap_views(sub, VIEWS, seed=1).c2w[f["siren"]["view"]].double()  # seed + submap index
    c2w_fused = torch.tensor(f["transform_matrix"], dtype=torch.float64) @ OPENCV_TO_OPENGL
    K = torch.tensor([[f["fl_x"], 0, f["cx"]], [0, f["fl_y"], f["cy"]], [0, 0, 1]], dtype=torch.float64)

    def project(c2w, X):
        Xc = X @ torch.linalg.inv(c2w)[:3, :3].T + torch.linalg.inv(c2w)[:3, 3]
        uvw = Xc @ K.T
        return uvw[:, :2] / uvw[:, 2:], Xc[:, 2]

    X = sub.means.double()
    uv_sub, z_sub = project(c2w_sub, X)
    uv_fused, z_fused = project(c2w_fused, T.apply(X))
    seen = (z_sub > 0) & (uv_sub >= 0).all(-1) & (uv_sub < torch.tensor([64.0, 48.0])).all(-1)
    assert seen.sum() > 100
    torch.testing.assert_close(uv_fused[seen], uv_sub[seen], atol=1e-3, rtol=0)
    torch.testing.assert_close(z_fused[seen], T.s * z_sub[seen], atol=1e-4, rtol=1e-5)
    assert (c2w_fused[:3, 3] - c2w_sub[:3, 3]).norm() > 1.0  # the pose was moved

    # The stored view is what the submap, moved into the fused frame, shows from the mapped camera.
    import cv2

    out = render_map(sub.transformed(T), PinholeCameras(c2w_fused[None].float(), K[None].float(), 64, 48))
    rgba = torch.from_numpy(cv2.imread(str(data / f["file_path"]), cv2.IMREAD_UNCHANGED)[..., [2, 1, 0, 3]]) / 255.0
    assert psnr(rgba[..., :3] * rgba[..., 3:], out.rgb[0]) > 35
    mask = torch.from_numpy(cv2.imread(str(data / f["mask_path"]), cv2.IMREAD_UNCHANGED))
    assert set(mask.unique().tolist()) <= {0, 255} and f["siren"]["coverage"] == pytest.approx((mask > 0).float().mean().item(), abs=1e-3)
    assert ((mask > 0) == (out.alpha[0, ..., 0] >= 0.5)).float().mean() > 0.99
    depth = torch.from_numpy(np.load(data / f["depth_file_path"]))
    inside = mask > 0
    torch.testing.assert_close(depth[inside], out.depth[0, ..., 0][inside], rtol=1e-3, atol=1e-3)


def test_fused_and_finetuned_runs_are_placed_in_the_reference_submaps_capture(fused, finetuned, tmp_path):
    """read_map gives a fused or finetuned run the data frame of its reference submap (the capture's world), not
    the identity of its own rendered dataset, and none when that submap is a plain map."""
    from siren_ns.geometry.frames import model_from_data

    root, doc, _, _ = fused
    assert (finetuned.config.parent / "dataparser_transforms.json").is_file()  # nerfstudio's, the identity
    assert "dataparser_transforms" not in read_map(finetuned.config).extra  # the reference a.ply has no world

    run_dir = tmp_path / "ft"
    shutil.copytree(finetuned.config.parent, run_dir)
    fake_ref = tmp_path / "ref_run" / "config.yml"  # a trained run as the reference: only its transform is read
    fake_ref.parent.mkdir()
    T_model_data = Sim3(0.29, Sim3.random(torch.Generator().manual_seed(3)).R, torch.tensor([0.5, -1.0, 2.0]))
    (fake_ref.parent / "dataparser_transforms.json").write_text(json.dumps(
        {"transform": torch.cat((T_model_data.R, (T_model_data.t / T_model_data.s)[:, None]), 1).tolist(),
         "scale": T_model_data.s}))
    rec = json.loads((run_dir / "siren_fused.json").read_text())
    T_fused_ref = Sim3(1.5, torch.eye(3), torch.tensor([1.0, 0.0, 0.0]))
    rec["submaps"][0].update(path=str(fake_ref), T_fused_submap=T_fused_ref.to_dict())
    (run_dir / "siren_fused.json").write_text(json.dumps(rec))
    got = model_from_data(read_map(run_dir / "config.yml").extra["dataparser_transforms"])
    x_data = torch.tensor([[0.3, 2.0, -1.0], [4.0, 0.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(got.apply(x_data), T_fused_ref.apply(T_model_data.apply(x_data)))
    rec["submaps"][0]["path"] = str(fake_ref.parent)  # the reference given by its run folder
    (run_dir / "siren_fused.json").write_text(json.dumps(rec))
    got = model_from_data(read_map(run_dir / "config.yml").extra["dataparser_transforms"])
    torch.testing.assert_close(got.apply(x_data), T_fused_ref.apply(T_model_data.apply(x_data)))


def test_finetuned_run_opens_in_nerfstudio_and_finetunes_again(finetuned, tmp_path):
    """eval_setup is how ns-viewer and ns-export open a run; a finetuned run is itself a fused output."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(finetuned.config, test_mode="inference")
    rgb = pipeline.model.get_outputs_for_camera(pipeline.datamanager.train_dataset.cameras[0:1])["rgb"]
    assert rgb.shape == (48, 64, 3) and rgb.std() > 0.02
    again = run(dataclasses.replace(_cfg(finetuned.config, tmp_path / "again", submaps=(1,)),
                                    views=ViewPlanConfig(orbit=1, random=1, width=32, height=24)))
    assert again.step == 22 and set(again.views) == {1}
    assert again.config.parent.parent.parent.name == "fused-finetuned"  # the suffix is not repeated
    history = read_fused_record(again.config).history
    assert [h["step"] for h in history] == [0, 20] and history[1]["finetuned_from"] == str(finetuned.config)


def test_bad_inputs_fail_before_training_and_write_nothing(fused, finetuned, tmp_path):
    from siren_ns.method.run_format import write_nerfstudio_run

    root, _, config, before = fused
    out = tmp_path / "out"
    plain = write_nerfstudio_run(read_map(root / "a.ply"), tmp_path / "plain", n_views=2, width=32, height=24)
    with pytest.raises(FinetuneError, match=r"config.yml: not a fused run of ns-siren-register") as e:
        run(_cfg(plain, out))
    assert e.value.code.startswith("ns-siren-finetune: ") and "\n" not in e.value.code
    with pytest.raises(FinetuneError, match="nope.yml: run config does not exist"):
        run(_cfg(tmp_path / "nope.yml", out))
    with pytest.raises(FinetuneError, match=r"a.ply: a Gaussian map file, not a nerfstudio run's config.yml"):
        run(_cfg(root / "a.ply", out))
    with pytest.raises(FinetuneError, match="--submaps 5: the fused run has 2 submaps"):
        run(_cfg(config, out, submaps=(5,)))
    with pytest.raises(FinetuneError, match="no view is usable"):
        run(_cfg(config, out, min_coverage=1.01))
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    with pytest.raises(FinetuneError, match="afile is a file, not a folder"):
        run(_cfg(config, afile))

    b, kept = root / "b.ply", root / "b.kept"
    shutil.move(b, kept)
    try:
        with pytest.raises(FinetuneError, match=r"b.ply: submap 1 of .*config.yml is missing"):
            run(_cfg(config, out))
        write_ply(read_map(root / "a.ply"), b)  # another map where the submap was
        with pytest.raises(FinetuneError, match=r"b.ply: has .* Gaussians, but the registration read .* changed"):
            run(_cfg(config, out))
    finally:
        shutil.move(kept, b)
    assert not out.exists()
    assert _digests(config.parent) == before


def test_command_line_refusal_and_help(tmp_path):
    exe = str(BIN / "ns-siren-finetune")
    res = subprocess.run([exe, "--load-config", str(tmp_path / "missing.yml")], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 1 and "Traceback" not in res.stderr and "missing.yml" in res.stderr
    res = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "--load-config" in res.stdout and "--views.random" in res.stdout
    assert "--mask-min-alpha" in res.stdout and "--submaps" in res.stdout


def test_view_support_is_the_masked_blending_weight_of_the_per_pixel_reference():
    from conftest import random_map
    from test_lift import reference_weights

    from siren_ns.finetune.prune import view_support
    from siren_ns.render.cameras import orbit_cameras

    gmap = random_map(25, sh_degree=1, seed=1, size=0.15)
    gmap.means[0] = torch.tensor([0.0, 0.0, 50.0])  # above every camera's view
    cams = orbit_cameras(torch.zeros(3), 2.5, 2, width=20, height=16, fov_x_deg=50)
    masks = [torch.zeros(16, 20, dtype=torch.bool) for _ in range(2)]
    masks[0][:, :10] = True
    masks[1][4:12] = True
    support = view_support(gmap, [(cams[i], masks[i]) for i in range(2)])
    ref = sum(reference_weights(gmap, cams[i].viewmats[0], cams[i].K[0], 20, 16)[0][masks[i].reshape(-1)].sum(0)
              for i in range(2))
    assert (ref > 0).sum() >= 5 and (ref == 0).sum() >= 1  # some Gaussians seen, some not
    torch.testing.assert_close(support, ref, atol=1e-4, rtol=1e-4)


def test_prune_removes_what_the_views_do_not_supervise(fused, tmp_path):
    from siren_ns.finetune.prune import dataset_views, view_support

    _, _, config, digests = fused
    probe = run(_cfg(config, tmp_path / "probe"))
    support = view_support(read_map(config), dataset_views(probe.dataset))
    threshold = float(support.median())
    ft = run(_cfg(config, tmp_path / "pruned", prune=True, prune_min_weight=threshold))
    kept = read_map(ft.config)
    assert len(kept) == int((support >= threshold).sum()) < len(support)
    history = read_fused_record(ft.config).history[-1]
    assert history["pruned"] == len(support) - len(kept)
    assert _digests(config.parent) == digests  # the fused run is untouched
    with pytest.raises(FinetuneError, match="would remove every Gaussian"):
        run(_cfg(config, tmp_path / "all", prune=True, prune_min_weight=1e12))
    assert not list((tmp_path / "all").rglob("config.yml"))


def test_finetuning_leaves_splatfactos_refinement_off_unless_asked(tmp_path):
    from siren_ns.method.config import semantic_splatfacto_config
    from siren_ns.method.finetune import finetune_config

    base = semantic_splatfacto_config()
    kw = dict(data=tmp_path, checkpoint=tmp_path / "step-000000100.ckpt", output_dir=tmp_path, experiment="x",
              timestamp="t", iterations=5000, device="cpu", start_step=100)
    off = finetune_config(base, **kw).pipeline.model
    assert off.stop_split_at == 0  # no split, clone or cull at any step
    assert off.reset_alpha_every * off.refine_every > 5100  # no opacity reset before the last step
    on = finetune_config(base, densify=True, **kw).pipeline.model
    assert (on.stop_split_at, on.reset_alpha_every) == (base.pipeline.model.stop_split_at,
                                                        base.pipeline.model.reset_alpha_every)
    assert on.stop_screen_size_at == 0 < base.pipeline.model.stop_screen_size_at  # not a new map's first steps


def test_submaps_with_training_cameras_are_rendered_at_and_near_them():
    """Each training camera once, then copies moved within the jitter bounds; planned views without cameras or
    with at_training_cameras off."""
    from siren_ns.io.training_cameras import TrainingCameras
    from siren_ns.render.cameras import look_at

    gmap = make_registration_pair(SUITES["easy"](0)).target
    eye = torch.tensor([[3.0, 0, 1], [0, 3, 1], [-3, 0, 1], [0, -3, 1]], dtype=torch.float64)
    c2w = look_at(eye, torch.zeros_like(eye), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    K = torch.tensor([[300.0, 0, 120], [0, 300, 160], [0, 0, 1]], dtype=torch.float64).expand(4, 3, 3)
    training = TrainingCameras(c2w, K.clone(), torch.tensor([[240, 320]] * 4, dtype=torch.float64))
    cfg = ViewPlanConfig(orbit=5, random=5, width=96, height=72, jitter_deg=4.0, jitter_distance=0.02)
    cams = plan_submap_views(gmap, cfg, seed=0, training=training)
    assert len(cams) == 10 and cams.width < cams.height  # portrait, like the photos
    assert cams.width * cams.height == pytest.approx(96 * 72, rel=0.03)
    got = cams.c2w.double()
    first = {tuple(p.tolist()) for p in got[:4, :3, 3].round(decimals=5)}
    assert first == {tuple(p.tolist()) for p in eye.round(decimals=5)}
    from siren_ns.render.view_planning import principal_frame

    _, _, plo, phi = principal_frame(gmap.means)
    diag = float((phi - plo).norm())
    for j in range(4, 10):
        d = (got[j, :3, 3] - eye).norm(dim=-1)
        k = int(d.argmin())  # the camera it was copied from: the nearest (copies move by at most 2 % of the box)
        assert float(d[k]) <= 0.02 * diag + 1e-5
        cos = ((torch.trace(got[j, :3, :3] @ c2w[k, :3, :3].T) - 1) / 2).clamp(-1, 1)
        assert math.degrees(math.acos(float(cos))) <= 4.0 + 1e-3
        assert float(d[k]) > 0  # the copy did move
    planned = plan_submap_views(gmap, dataclasses.replace(cfg, at_training_cameras=False), seed=0, training=training)
    torch.testing.assert_close(planned.c2w, plan_submap_views(gmap, cfg, seed=0).c2w)


def test_views_of_a_submap_in_a_background_shell_are_planned_around_its_scene():
    from siren_ns.bench.synthetic import SceneConfig, make_scene, with_background_shell
    from siren_ns.registration.content import ContentConfig

    scene = make_scene(SceneConfig(n_gaussians=4_000))
    shelled = with_background_shell(scene, len(scene))
    lo, hi = scene.robust_box()
    centre, diag = (lo + hi) / 2, float((hi - lo).norm())
    cfg = ViewPlanConfig(orbit=8, random=0)

    def mean_distance(gmap, c):
        return float((plan_submap_views(gmap, c).c2w[:, :3, 3].double() - centre).norm(dim=-1).mean()) / diag

    alone = mean_distance(scene, cfg)
    assert abs(mean_distance(shelled, cfg) - alone) < 0.2 * alone  # the content box: the smaller half's
    assert mean_distance(shelled, dataclasses.replace(cfg, content=ContentConfig(enabled=False))) > 2 * alone
