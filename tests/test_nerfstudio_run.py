"""siren_ns.io.nerfstudio_run on real-format splatfacto runs built with nerfstudio's own config,
optimizer and scheduler classes (no dataset, no training)."""

from __future__ import annotations

import copy
import json
import os
import pickle
import shutil
from collections import OrderedDict
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml

from siren_ns.gaussians import SH_REST_SIZES
from siren_ns.io import MapReadError, read_map, read_nerfstudio_run
from siren_ns.io.nerfstudio_run import SEMANTIC_KEY, read_run_config, register_safe_globals

TIMESTAMP = "2024-05-01_120000"
PARAMS = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")


@pytest.fixture(scope="module")
def ns():
    """nerfstudio's splatfacto method config and Optimizers (importing them takes a few seconds)."""
    from nerfstudio.configs.method_configs import method_configs
    from nerfstudio.engine.optimizers import Optimizers

    return SimpleNamespace(splatfacto=method_configs["splatfacto"], Optimizers=Optimizers)


class _Model(torch.nn.Module):
    """Holds parameters under splatfacto's attribute names, so state_dict() keys match."""

    def __init__(self, params: dict):
        super().__init__()
        self.device_indicator_param = torch.nn.Parameter(torch.empty(0))
        self.gauss_params = torch.nn.ParameterDict(params)


class _Pipeline(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self._model = model


def _gaussians(n: int, sh_degree: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "means": torch.randn(n, 3, generator=g),
        "scales": torch.randn(n, 3, generator=g) - 3,
        "quats": torch.randn(n, 4, generator=g),
        "features_dc": torch.randn(n, 3, generator=g),
        "features_rest": torch.randn(n, SH_REST_SIZES[sh_degree], 3, generator=g) * 0.1,
        "opacities": torch.randn(n, 1, generator=g),
    }


def make_checkpoint(ns, cfg, step: int, n: int = 32, sh_degree: int = 3, seed: int = 0) -> dict:
    """A checkpoint with the structure of nerfstudio's Trainer.save_checkpoint, after one optimizer step."""
    params = {k: torch.nn.Parameter(v) for k, v in _gaussians(n, sh_degree, seed).items()}
    pipeline = _Pipeline(_Model(params))
    param_groups = {name: [params[name]] for name in PARAMS}  # SplatfactoModel.get_gaussian_param_groups
    optimizers = ns.Optimizers(copy.deepcopy(cfg.optimizers), param_groups)
    for p in params.values():
        p.grad = torch.ones_like(p)
    optimizers.optimizer_step_all()
    optimizers.scheduler_step_all(step)
    scaler = torch.amp.GradScaler("cpu", enabled=True)  # as a mixed-precision run would save it
    return {
        "step": step,
        "pipeline": pipeline.state_dict(),
        "optimizers": {k: v.state_dict() for k, v in optimizers.optimizers.items()},
        "schedulers": {k: v.state_dict() for k, v in optimizers.schedulers.items()},
        "scalers": scaler.state_dict(),
    }


def make_run(ns, root: Path, *, step: int = 1000, sh_degree: int = 3, edit_cfg=None, edit_ckpt=None,
             ckpt_name: str | None = None) -> SimpleNamespace:
    """A run dir like `ns-train splatfacto` leaves: <output_dir>/scene/splatfacto/<timestamp>/."""
    cfg = copy.deepcopy(ns.splatfacto)
    cfg.output_dir = root / "outputs"
    cfg.experiment_name = "scene"
    cfg.timestamp = TIMESTAMP
    cfg.pipeline.model.sh_degree = sh_degree
    if edit_cfg:
        edit_cfg(cfg)
    cfg.save_config()  # nerfstudio's own writer: yaml.dump(cfg) -> config.yml
    config = cfg.get_base_dir() / "config.yml"
    ckpt = make_checkpoint(ns, cfg, step, sh_degree=sh_degree)
    if edit_ckpt:
        edit_ckpt(ckpt)
    ckpt_dir = cfg.get_checkpoint_dir()
    ckpt_dir.mkdir(parents=True)
    ckpt_path = ckpt_dir / (ckpt_name or f"step-{step:09d}.ckpt")
    torch.save(ckpt, ckpt_path)
    return SimpleNamespace(config=config, dir=config.parent, ckpt=ckpt_path, state=ckpt["pipeline"])


def snapshot(root: Path) -> dict:
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_real_config_is_read_as_plain_data(ns, tmp_path):
    run = make_run(ns, tmp_path)
    text = run.config.read_text()
    assert "!!python/object:nerfstudio.engine.trainer.TrainerConfig" in text  # really nerfstudio's format
    cfg = read_run_config(run.config)
    assert cfg["method_name"] == "splatfacto"
    assert cfg["experiment_name"] == "scene" and cfg["timestamp"] == TIMESTAMP
    assert cfg["relative_model_dir"] == "nerfstudio_models"
    assert cfg["output_dir"] == str(tmp_path / "outputs")
    assert cfg["pipeline"]["model"]["sh_degree"] == 3
    assert cfg["pipeline"]["model"]["_target"] == "nerfstudio.models.splatfacto.SplatfactoModel"
    assert cfg["pipeline"]["model"]["grid_shape"] == [16, 16, 8]
    # the loader is a subclass: plain SafeLoader still refuses python tags
    with pytest.raises(yaml.constructor.ConstructorError):
        yaml.safe_load(text)


def test_round_trip(ns, tmp_path):
    run = make_run(ns, tmp_path)
    before = snapshot(tmp_path)
    gmap = read_nerfstudio_run(run.config)
    s = run.state
    for got, key in [(gmap.means, "means"), (gmap.quats, "quats"), (gmap.log_scales, "scales"),
                     (gmap.opacity_logits, "opacities"), (gmap.sh_dc, "features_dc"),
                     (gmap.sh_rest, "features_rest")]:
        assert torch.equal(got, s[f"_model.gauss_params.{key}"]), key
    assert gmap.sh_degree == 3 and len(gmap) == 32 and gmap.features is None and gmap.encoder is None
    assert gmap.source == str(run.config)
    assert gmap.extra["config_path"] == str(run.config)
    assert gmap.extra["checkpoint"] == str(run.ckpt)
    assert gmap.extra["step"] == 1000 and gmap.extra["method_name"] == "splatfacto"
    assert "dataparser_transforms" not in gmap.extra
    for other in (read_map(run.config), read_map(run.dir), read_nerfstudio_run(run.dir)):
        assert torch.equal(other.means, gmap.means)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("sh_degree", [0, 1, 2])
def test_lower_sh_degrees(ns, tmp_path, sh_degree):
    run = make_run(ns, tmp_path, sh_degree=sh_degree)
    gmap = read_nerfstudio_run(run.config)
    assert gmap.sh_degree == sh_degree
    assert torch.equal(gmap.sh_rest, run.state["_model.gauss_params.features_rest"])


@pytest.mark.parametrize("key", [SEMANTIC_KEY])
def test_semantic_features_and_encoder(ns, tmp_path, key):
    feats = torch.randn(32, 16).half()

    def edit_cfg(cfg):
        cfg.method_name = "semantic-splatfacto"
        cfg.pipeline.model.encoder = "dinov2_vits14"

    run = make_run(ns, tmp_path, edit_cfg=edit_cfg, edit_ckpt=lambda c: c["pipeline"].__setitem__(key, feats))
    gmap = read_nerfstudio_run(run.config)
    assert torch.equal(gmap.features, feats) and gmap.features.dtype == torch.float16
    assert gmap.encoder == "dinov2_vits14"
    assert gmap.extra["method_name"] == "semantic-splatfacto"


def test_ddp_prefixed_state(ns, tmp_path):
    def ddp(c):
        c["pipeline"] = OrderedDict((k.replace("_model.", "_model.module.", 1), v) for k, v in c["pipeline"].items())

    run = make_run(ns, tmp_path, edit_ckpt=ddp)
    gmap = read_nerfstudio_run(run.config)
    assert torch.equal(gmap.means, run.state["_model.module.gauss_params.means"])


def test_dataparser_transforms(ns, tmp_path):
    run = make_run(ns, tmp_path)
    transforms = {"transform": [[1.0, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]], "scale": 0.25}
    (run.dir / "dataparser_transforms.json").write_text(json.dumps(transforms))
    assert read_nerfstudio_run(run.config).extra["dataparser_transforms"] == transforms


@pytest.mark.parametrize("names", [
    ("step-000000999.ckpt", "step-000001000.ckpt"),
    ("step-999.ckpt", "step-1000.ckpt"),
    ("step-2000.ckpt", "step-000010000.ckpt"),  # mixed padding
])
def test_newest_step_by_number(ns, tmp_path, names):
    run = make_run(ns, tmp_path, ckpt_name="unused")
    run.ckpt.unlink()
    cfg = copy.deepcopy(ns.splatfacto)
    for seed, name in enumerate(names):
        torch.save(make_checkpoint(ns, cfg, step=int(name[5:-5]), seed=seed), run.ckpt.parent / name)
    (run.ckpt.parent / "step-latest.ckpt").write_bytes(b"not a checkpoint")  # no number: ignored
    (run.ckpt.parent / "notes.txt").write_text("hi")
    gmap = read_nerfstudio_run(run.config)
    want = torch.load(run.ckpt.parent / names[-1], weights_only=True)
    assert gmap.extra["checkpoint"] == str(run.ckpt.parent / names[-1])
    assert gmap.extra["step"] == int(names[-1][5:-5])
    assert torch.equal(gmap.means, want["pipeline"]["_model.gauss_params.means"])


def test_moved_run_still_loads(ns, tmp_path):
    run = make_run(ns, tmp_path / "a")
    moved = tmp_path / "b" / "renamed"
    moved.parent.mkdir()
    shutil.move(tmp_path / "a" / "outputs", moved)
    config = moved / "scene" / "splatfacto" / TIMESTAMP / "config.yml"
    assert not Path(read_run_config(config)["output_dir"]).exists()
    gmap = read_nerfstudio_run(config)
    assert torch.equal(gmap.means, run.state["_model.gauss_params.means"])
    assert gmap.extra["checkpoint"].startswith(str(moved))


def test_custom_relative_model_dir(ns, tmp_path):
    run = make_run(ns, tmp_path, edit_cfg=lambda c: setattr(c, "relative_model_dir", Path("models") / "ckpts"))
    assert run.ckpt.parent == run.dir / "models" / "ckpts"
    assert read_nerfstudio_run(run.config).extra["checkpoint"] == str(run.ckpt)


def test_config_is_never_executed(ns, tmp_path):
    run = make_run(ns, tmp_path)
    marker = tmp_path / "pwned"
    payload = f'!!python/object/apply:os.system ["touch {marker}"]'
    text = run.config.read_text().replace("vis: viewer", f"vis: {payload}")
    text = text.replace("method_name: splatfacto", f"method_name: splatfacto\nhook: {payload}")
    run.config.write_text(text)
    yaml.load(text, Loader=yaml.UnsafeLoader)  # the payload is live ...
    assert marker.exists()
    marker.unlink()
    gmap = read_nerfstudio_run(run.config)  # ... but reading the run does not run it
    assert not marker.exists()
    assert read_run_config(run.config)["hook"] == [f"touch {marker}"]
    assert len(gmap) == 32


def test_safe_globals_let_nerfstudios_own_loader_read_the_checkpoint(ns, tmp_path):
    from nerfstudio.utils.eval_utils import eval_load_checkpoint

    run = make_run(ns, tmp_path)
    saved = torch.serialization.get_safe_globals()
    torch.serialization.clear_safe_globals()
    try:
        # np.float64 learning rates from ExponentialDecayScheduler are all that needs allowing
        unsafe = set(torch.serialization.get_unsafe_globals_in_checkpoint(str(run.ckpt)))
        assert unsafe in ({"numpy.core.multiarray.scalar", "numpy.dtype"},
                          {"numpy._core.multiarray.scalar", "numpy.dtype"})
        with pytest.raises(pickle.UnpicklingError):
            torch.load(run.ckpt, map_location="cpu")  # torch's default: weights_only=True
        allowed = register_safe_globals()
        assert register_safe_globals() == allowed
        assert len(torch.serialization.get_safe_globals()) == len(allowed) == 4  # idempotent, nothing else
        loaded = {}
        config = SimpleNamespace(load_dir=run.ckpt.parent, load_step=None)
        pipeline = SimpleNamespace(load_pipeline=lambda state, step: loaded.update(state=state, step=step))
        path, step = eval_load_checkpoint(config, pipeline)
        assert path == run.ckpt and step == 1000 and loaded["step"] == 1000
        assert torch.equal(loaded["state"]["_model.gauss_params.means"], run.state["_model.gauss_params.means"])
    finally:
        torch.serialization.clear_safe_globals()
        torch.serialization.add_safe_globals(saved)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _set(key, value):
    return lambda c: c["pipeline"].__setitem__(key, value)


def _break_run(kind: str, run, tmp_path: Path):
    """Damage `run` one way; -> (path to call with, file the message must name, problem text)."""
    register_safe_globals()
    ckpt = torch.load(run.ckpt, weights_only=True)

    def save(edit):
        edit(ckpt)
        torch.save(ckpt, run.ckpt)

    if kind == "config missing":
        run.config.unlink()
        return run.config, run.config, "does not exist"
    if kind == "config not yaml":
        run.config.write_text("method_name: [splatfacto\n  : {")
        return run.config, run.config, "not a YAML file"
    if kind == "config binary":
        run.config.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe")
        return run.config, run.config, "not a YAML file"
    if kind == "config not nerfstudio":
        run.config.write_text("name: something else\nvalues: [1, 2]\n")
        return run.config, run.config, "no method_name"
    if kind == "no model dir":
        shutil.rmtree(run.ckpt.parent)
        return run.config, run.config, "no checkpoint directory"
    if kind == "no ckpt":
        run.ckpt.unlink()
        (run.ckpt.parent / "step-final.ckpt").write_bytes(b"")
        return run.config, run.config, "no step-*.ckpt"
    if kind in ("truncated", "truncated tail", "empty ckpt", "corrupt ckpt"):
        raw = run.ckpt.read_bytes()
        data = {"truncated": raw[: len(raw) // 2], "truncated tail": raw[:-16], "empty ckpt": b"",
                "corrupt ckpt": raw.replace(b"gauss_params", b"\xff\x00\xfe\x01\xfd" * 2 + b"xx")}[kind]
        run.ckpt.write_bytes(data)
        return run.config, run.ckpt, "truncated or corrupt"
    if kind == "code in ckpt":
        save(_set("_model.hook", _Evil(tmp_path / "pwned")))
        return run.config, run.ckpt, "refusing to unpickle"
    if kind == "no pipeline":
        torch.save({"step": 3, "model": {}}, run.ckpt)
        return run.config, run.ckpt, "not a nerfstudio checkpoint"
    if kind == "nerfacto ckpt":
        torch.save({"step": 3, "pipeline": {"_model.field.mlp_base.params": torch.zeros(8)}}, run.ckpt)
        return run.config, run.ckpt, "not a Gaussian splatting checkpoint"
    if kind == "missing opacities":
        save(lambda c: c["pipeline"].pop("_model.gauss_params.opacities"))
        return run.config, run.ckpt, "missing ['_model.gauss_params.opacities']"
    if kind == "bad sh count":
        save(_set("_model.gauss_params.features_rest", torch.zeros(32, 5, 3)))
        return run.config, run.ckpt, "5 coefficients per channel, matching no SH degree"
    if kind == "sh degree vs config":
        save(_set("_model.gauss_params.features_rest", torch.zeros(32, 8, 3)))
        return run.config, run.ckpt, "degree-2 SH but the run config says sh_degree 3"
    if kind == "bad means shape":
        save(_set("_model.gauss_params.means", torch.zeros(32, 2)))
        return run.config, run.ckpt, "means has shape (32, 2)"
    if kind == "count mismatch":
        save(_set("_model.gauss_params.quats", torch.zeros(31, 4)))
        return run.config, run.ckpt, "quats has shape (31, 4), expected (32, 4)"
    if kind == "int tensor":
        save(_set("_model.gauss_params.opacities", torch.zeros(32, 1, dtype=torch.int64)))
        return run.config, run.ckpt, "expected floating point"
    if kind == "bad semantic":
        save(_set(SEMANTIC_KEY, torch.zeros(30, 8)))
        return run.config, run.ckpt, "semantic features have shape (30, 8)"
    if kind == "nan":
        save(lambda c: c["pipeline"]["_model.gauss_params.means"].__setitem__((3, 1), float("nan")))
        return run.config, run.ckpt, "1 of 32 Gaussians have NaN/inf"
    if kind == "bad transforms json":
        bad = run.dir / "dataparser_transforms.json"
        bad.write_text("{not json")
        return run.config, bad, "not valid JSON"
    if kind == "read_map unknown kind":
        other = tmp_path / "map.npz"
        other.write_bytes(b"PK")
        return other, other, "expected a 3DGS .ply file"
    if kind == "read_map empty dir":
        empty = tmp_path / "empty_run"
        empty.mkdir()
        return empty, empty, "folder holds no config.yml"
    raise AssertionError(kind)


BAD_KINDS = ["config missing", "config not yaml", "config binary", "config not nerfstudio", "no model dir",
             "no ckpt", "truncated", "truncated tail", "empty ckpt", "corrupt ckpt", "code in ckpt", "no pipeline",
             "nerfacto ckpt", "missing opacities", "bad sh count", "sh degree vs config", "bad means shape",
             "count mismatch", "int tensor", "bad semantic", "nan", "bad transforms json",
             "read_map unknown kind", "read_map empty dir"]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_inputs_raise_map_read_error(ns, tmp_path, kind):
    run = make_run(ns, tmp_path)
    call_path, named, problem = _break_run(kind, run, tmp_path)
    before = snapshot(tmp_path)
    with pytest.raises(MapReadError) as err:
        read_map(call_path)
    msg = str(err.value)
    assert str(named) in msg and problem in msg, msg
    assert "\n" not in msg
    assert err.value.path == named
    assert snapshot(tmp_path) == before  # nothing written, nothing changed
    assert not (tmp_path / "pwned").exists()


def test_drop_invalid(ns, tmp_path):
    def poison(c):
        c["pipeline"]["_model.gauss_params.scales"][5, 0] = float("inf")
        c["pipeline"]["_model.gauss_params.features_rest"][7, 2, 1] = float("nan")

    run = make_run(ns, tmp_path, edit_ckpt=poison)
    gmap = read_nerfstudio_run(run.config, drop_invalid=True)
    keep = torch.ones(32, dtype=torch.bool)
    keep[[5, 7]] = False
    assert len(gmap) == 30
    assert torch.equal(gmap.means, run.state["_model.gauss_params.means"][keep])


def test_degree_zero_colour_logits_become_sh(ns, tmp_path):
    """splatfacto at sh_degree 0 stores rgb logits; the map holds SH dc (rgb = 0.5 + C0·dc)."""
    run = make_run(ns, tmp_path, sh_degree=0)
    gmap = read_nerfstudio_run(run.config)
    rgb = torch.sigmoid(run.state["_model.gauss_params.features_dc"])
    torch.testing.assert_close(gmap.sh_dc * 0.28209479177387814 + 0.5, rgb)
