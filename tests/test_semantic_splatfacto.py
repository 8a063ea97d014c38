"""semantic-splatfacto on CPU: training through nerfstudio's Trainer, baked features, held-out
feature cosine, runs written from a GaussianMap opening in nerfstudio, and bad input."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from siren_ns.bench.datasets import make_synthetic_dataset
from siren_ns.bench.synthetic import SceneConfig, make_scene
from siren_ns.images import psnr
from siren_ns.io import read_map, read_ply
from siren_ns.method.datamanager import SemanticSetupError
from siren_ns.render import render_map

from siren_ns.bench.training import small_train_config, train

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    return make_synthetic_dataset(root / "data", SceneConfig(n_gaussians=6000), n_views=16, width=128, height=96,
                                  n_seed_points=1500).parent


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    cfg = small_train_config(dataset, out, steps=80, cache_dir=out / "cache")
    return train(cfg)


def _config_path(trainer) -> Path:
    return trainer.base_dir / "config.yml"


def test_checkpoint_reads_into_gaussian_map_with_baked_features(trained):
    gmap = read_map(_config_path(trained))
    model = trained.pipeline.model
    assert gmap.features is not None and gmap.features.dtype == torch.float16
    assert gmap.features.shape == (model.num_points, 64) and gmap.encoder == "xfeat"
    # Baked = ψ(μ) of the Gaussians as saved, though densification changed N during training.
    with torch.no_grad():
        psi = model.semantic_field(gmap.means)
    torch.testing.assert_close(gmap.features.float(), psi, atol=2e-3, rtol=2e-3)
    assert len(gmap) != 1500  # densification ran and the features followed it


def test_trained_run_opens_for_viewing_without_its_encoder(trained):
    """eval_setup (ns-viewer, ns-export) builds the model before the checkpoint and without the
    encoder: the field's width comes from the checkpoint."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(_config_path(trained), test_mode="inference")
    model = pipeline.model
    assert model.semantic_field is not None and model.feature_dim == 64 and model.encoder_name == "xfeat"
    out = model.get_outputs_for_camera(pipeline.datamanager.train_dataset.cameras[0:1])
    assert out["semantic_pca"].shape[-1] == 3
    assert "encoder" not in pipeline.datamanager.__dict__  # never built


def test_heldout_feature_cosine_beats_mean_feature_baseline(trained):
    model, dm = trained.pipeline.model, trained.pipeline.datamanager
    model.eval()
    train_feats = torch.cat([f.float().reshape(-1, f.shape[-1]) for f in dm.train_features])
    mean_dir = torch.nn.functional.normalize(train_feats.mean(0), dim=0)
    ours, baseline = [], []
    for i in range(len(dm.eval_dataset)):
        batch = dict(dm.cached_eval[i], semantic_features=dm.eval_features[i])
        with torch.no_grad():
            out = model.get_outputs_for_camera(dm.eval_dataset.cameras[i : i + 1])
            pts, target, w = model._semantic_samples(out, batch, 4096, generator=torch.Generator().manual_seed(i))
            cos = torch.nn.functional.cosine_similarity(model.semantic_field(pts), target, dim=-1)
            ours.append((cos * w).sum() / w.sum())
        baseline.append(((target @ mean_dir) * w).sum() / w.sum())
    ours, baseline = torch.stack(ours).mean().item(), torch.stack(baseline).mean().item()
    print(f"held-out feature cosine: field {ours:.4f}, mean-feature baseline {baseline:.4f}")
    assert ours > baseline + 0.01
    assert "semantic_cosine" in model.get_image_metrics_and_images(out, batch)[0]


@pytest.fixture(scope="module")
def written_run(tmp_path_factory):
    from siren_ns.method.run_format import write_nerfstudio_run

    gmap = make_scene(SceneConfig(n_gaussians=4000, sh_degree=2))
    gmap.features = torch.randn(len(gmap), 16).half()
    gmap.encoder = "xfeat"
    out = tmp_path_factory.mktemp("written")
    return gmap, write_nerfstudio_run(gmap, out / "fused", n_views=6, width=80, height=60)


def test_written_run_renders_through_nerfstudio_eval_setup(written_run):
    from nerfstudio.utils.eval_utils import eval_setup

    gmap, config = written_run
    assert config.is_file() and config.parent.parent.name == "semantic-splatfacto"
    _, pipeline, _, _ = eval_setup(config, test_mode="inference")
    cams = pipeline.datamanager.train_dataset.cameras
    from siren_ns.method.model import viewmats_from_nerfstudio
    from siren_ns.render import PinholeCameras

    for i in range(len(cams)):
        ns_rgb = pipeline.model.get_outputs_for_camera(cams[i : i + 1])["rgb"]
        c2w = torch.linalg.inv(viewmats_from_nerfstudio(cams[i : i + 1].camera_to_worlds))
        ours = render_map(gmap, PinholeCameras(c2w, cams[i : i + 1].get_intrinsics_matrices(), 80, 60)).rgb[0]
        assert psnr(ns_rgb, ours.clamp(0, 1)) >= 40
    back = read_map(config)
    assert torch.equal(back.means, gmap.means) and torch.equal(back.features, gmap.features)


def test_ns_export_of_written_run_equals_the_map(written_run, tmp_path):
    gmap, config = written_run
    subprocess.run([str(BIN / "ns-export"), "gaussian-splat", "--load-config", str(config), "--output-dir",
                    str(tmp_path)], check=True, capture_output=True, timeout=300)
    exported = read_ply(tmp_path / "splat.ply")
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest"):
        assert torch.equal(getattr(exported, name), getattr(gmap, name)), name
    assert exported.features is None  # ns-export drops what splatfacto does not know


def test_fused_style_map_trains_from_baked_features(written_run, tmp_path):
    """A run with baked features and no field (what fusion writes) keeps training; features follow densification."""
    import yaml

    gmap, config = written_run
    cfg = yaml.load(config.read_text(), Loader=yaml.Loader)  # our own file: nerfstudio loads it this way
    cfg.machine.device_type = "cpu"
    cfg.load_dir = config.parent / "nerfstudio_models"
    cfg.output_dir = tmp_path
    cfg.max_num_iterations = 12
    cfg.steps_per_save = 12
    cfg.vis = "tensorboard"
    cfg.pipeline.model.warmup_length = 2
    cfg.pipeline.model.refine_every = 5
    cfg.pipeline.model.densify_grad_thresh = 1e-9
    cfg.pipeline.datamanager.feature_cache_dir = tmp_path / "cache"
    trainer = train(cfg)
    model = trainer.pipeline.model
    assert model.semantic_field is None and model.num_points != len(gmap)
    assert model.semantic_features.shape == (model.num_points, 16) and not model.semantic_features.requires_grad
    back = read_map(trainer.base_dir / "config.yml")
    assert back.features.shape == (len(back), 16)


def test_bad_dataset_path_and_encoder_fail_before_training(dataset, tmp_path):
    cfg = small_train_config(tmp_path / "nope", tmp_path, steps=1, cache_dir=tmp_path / "c")
    with pytest.raises(SemanticSetupError, match="nope: dataset path does not exist"):
        cfg.pipeline.datamanager.setup(device="cpu")
    (tmp_path / "empty").mkdir()
    cfg = small_train_config(tmp_path / "empty", tmp_path, steps=1, cache_dir=tmp_path / "c")
    with pytest.raises(SemanticSetupError, match="empty/transforms.json does not exist"):
        cfg.pipeline.datamanager.setup(device="cpu")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "transforms.json").write_text("{not json")
    cfg = small_train_config(broken, tmp_path, steps=1, cache_dir=tmp_path / "c")
    with pytest.raises(SemanticSetupError, match="broken: a dataset file is not valid JSON"):
        cfg.pipeline.datamanager.setup(device="cpu")
    cfg = small_train_config(dataset, tmp_path, steps=1, cache_dir=tmp_path / "c")
    cfg.pipeline.datamanager.encoder = "no-such-encoder"
    with pytest.raises(SemanticSetupError, match="xfeat"):
        cfg.pipeline.datamanager.setup(device="cpu")


def test_missing_clip_weights_fail_before_training_and_name_the_offline_encoder(dataset, tmp_path, monkeypatch):
    pytest.importorskip("open_clip")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf" / "hub"))
    cfg = small_train_config(dataset, tmp_path, steps=1, cache_dir=tmp_path / "c")
    cfg.pipeline.datamanager.encoder = "openclip"
    with pytest.raises(SemanticSetupError, match="CLIP weights .* missing(.|\n)*encoder xfeat"):
        cfg.pipeline.datamanager.setup(device="cpu")


def test_unreadable_image_is_named(dataset, tmp_path):
    broken = tmp_path / "data"
    shutil.copytree(dataset, broken)
    (broken / "images" / "frame_00003.png").write_bytes(b"not a png")
    cfg = small_train_config(broken, tmp_path, steps=1, cache_dir=tmp_path / "c")
    with pytest.raises(SemanticSetupError, match="frame_00003.png: unreadable image"):
        cfg.pipeline.datamanager.setup(device="cpu")


def test_ns_train_lists_the_method_and_its_options():
    out = subprocess.run([str(BIN / "ns-train"), "semantic-splatfacto", "--help"], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    text = " ".join(out.stdout.split())
    assert "semantic-l2-weight" in text and "weight of the squared feature error" in text
    assert "--pipeline.datamanager.encoder" in text


def test_viewer_outputs_pca_and_relevancy(written_run):
    from nerfstudio.utils.eval_utils import eval_setup

    _, config = written_run
    _, pipeline, _, _ = eval_setup(config, test_mode="inference")
    model = pipeline.model
    cam = pipeline.datamanager.train_dataset.cameras[0:1]
    out = model.get_outputs_for_camera(cam)
    assert out["semantic_pca"].shape == (60, 80, 3) and "relevancy" not in out
    assert not hasattr(model, "viewer_query")  # xfeat has no text tower: no text box
    with pytest.raises(ValueError, match="no text tower"):
        model.set_semantic_query("a chair")
    q = torch.nn.functional.normalize(torch.randn(5, 16, generator=torch.Generator().manual_seed(0)), dim=-1)
    model._query = q  # what set_semantic_query stores: the query and LERF's four negatives
    rel = model.get_outputs_for_camera(cam)["relevancy"]
    covered = out["accumulation"][..., 0] > 0.9
    assert rel.shape == (60, 80, 1) and (rel[covered] > 0).all() and (rel[covered] < 1).all()
    model.set_semantic_query("")
    assert "relevancy" not in model.get_outputs_for_camera(cam)


def test_text_box_appears_for_encoders_with_text(written_run):
    from nerfstudio.data.scene_box import SceneBox

    from siren_ns.method.model import SemanticSplatfactoModelConfig

    cfg = SemanticSplatfactoModelConfig(semantic_field=False, feature_dim=8, encoder="openclip", num_random=16)
    model = cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3])), num_train_data=1, metadata={})
    assert model.viewer_query.name == "Semantic query"


def test_ns_viewer_serves_a_written_run(written_run):
    """ns-viewer loads the run on a CPU and serves it (it runs until stopped)."""
    import socket
    import time

    _, config = written_run
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [str(BIN / "ns-viewer"), "--load-config", str(config), "--viewer.websocket-port", str(port),
         "--viewer.websocket-host", "127.0.0.1"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        deadline = time.time() + 240
        served = False
        while time.time() < deadline and proc.poll() is None:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    served = True
                    break
            except OSError:
                time.sleep(1)
        assert served, f"ns-viewer did not serve (exit {proc.poll()}):\n{proc.stdout.read()[-3000:] if proc.poll() is not None else ''}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_closed_form_viewmat_is_the_inverse_pose():
    from siren_ns.method.model import c2w_opencv_from_nerfstudio, viewmats_from_nerfstudio
    from siren_ns.render.cameras import OPENCV_TO_OPENGL

    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(5, 4, generator=g, dtype=torch.float64), dim=-1)
    w, x, y, z = q.unbind(-1)
    R = torch.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1).view(5, 3, 3)
    c2w_gl = torch.cat((R, torch.randn(5, 3, 1, generator=g, dtype=torch.float64) * 10), -1)
    full = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    full[:, :3] = c2w_gl
    torch.testing.assert_close(c2w_opencv_from_nerfstudio(c2w_gl), full @ OPENCV_TO_OPENGL)
    torch.testing.assert_close(viewmats_from_nerfstudio(c2w_gl), torch.linalg.inv(full @ OPENCV_TO_OPENGL))


def test_feature_sampler_matches_the_cache_sampler():
    from siren_ns.method.model import sample_features_at
    from siren_ns.semantics.cache import sample_features

    g = torch.Generator().manual_seed(1)
    fmap = torch.randn(12, 20, 8, generator=g).half()
    uv = torch.rand(300, 2, generator=g) * torch.tensor([160.0, 96.0])
    torch.testing.assert_close(sample_features_at(fmap, uv[:, 0], uv[:, 1], 160, 96),
                               sample_features(fmap, uv, (160, 96)), rtol=1e-5, atol=1e-6)


def _sampling_model(min_alpha=0.5):
    from types import SimpleNamespace

    from siren_ns.method.model import SemanticSplatfactoModel

    cfg = SimpleNamespace(semantic_min_alpha=min_alpha, semantic_moves_geometry=False)
    model = SimpleNamespace(config=cfg)
    model._pixel_table = lambda H, W, device: SemanticSplatfactoModel._pixel_table(model, H, W, device)
    return SimpleNamespace(config=cfg, sample=lambda *a, **k: SemanticSplatfactoModel._semantic_samples(model, *a, **k))


def _sampling_outputs(alpha):
    H, W = alpha.shape
    K = torch.tensor([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    depth = torch.rand(H, W, 1, generator=torch.Generator().manual_seed(5)) + 1
    return {"accumulation": alpha[..., None], "expected_depth": depth, "K": K, "c2w_opencv": torch.eye(4)}


def test_fixed_size_sampling_draws_covered_pixels_without_replacement():
    g = torch.Generator().manual_seed(2)
    H, W = 30, 40
    alpha = (torch.rand(H, W, generator=g) > 0.3).float()  # about 840 covered pixels
    out, m = _sampling_outputs(alpha), _sampling_model()
    batch = {"semantic_features": torch.randn(6, 8, 4)}
    counts = torch.zeros(H * W)
    for i in range(200):
        pts, tgt, w = m.sample(out, batch, 256, generator=torch.Generator().manual_seed(i))
        assert pts.shape == (256, 3) and tgt.shape == (256, 4) and torch.equal(w, torch.ones(256))
        # Points lie on their pixels' rays at the rendered depth: recover the pixels.
        uv = pts[:, :2] / pts[:, 2:] * 50 + torch.tensor([W / 2, H / 2])
        pix = (uv[:, 1] - 0.5).round().long() * W + (uv[:, 0] - 0.5).round().long()
        assert torch.unique(pix).numel() == 256 and (alpha.flatten()[pix] > 0.5).all()
        torch.testing.assert_close(pts[:, 2], out["expected_depth"].flatten()[pix])
        counts[pix] += 1
    covered = alpha.flatten() > 0.5
    assert counts[~covered].sum() == 0
    expected = 200 * 256 / covered.sum()  # uniform over the covered pixels
    assert (counts[covered].mean() - expected).abs() < 1e-3 and counts[covered].std() < 0.25 * expected

    # Fewer covered pixels than asked for: all of them, and weight 0 (with finite points) for the rest.
    alpha = torch.zeros(H, W)
    alpha[3, 5:15] = 0.9
    pts, tgt, w = m.sample(_sampling_outputs(alpha), batch, 64)
    assert w.sum() == 10 and torch.isfinite(pts).all() and (pts[w == 0] == 0).all()
    # The weighted loss is the mean over the covered samples.
    from siren_ns.method.model import semantic_loss_terms

    psi = torch.nn.Linear(3, 4)
    l2, cos = semantic_loss_terms(psi, pts, tgt, w, 1.0, 0.5)
    keep = w > 0
    pred = psi(pts[keep])
    torch.testing.assert_close(l2, (pred - tgt[keep]).pow(2).sum(-1).mean())
    torch.testing.assert_close(cos, -0.5 * torch.nn.functional.cosine_similarity(pred, tgt[keep], dim=-1).mean())
