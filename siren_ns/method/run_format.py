"""semantic-splatfacto's run format, owned here (siren_ns.io only reads runs): a GaussianMap written as a
nerfstudio run that ns-viewer, ns-export and ns-siren-finetune open, and the dataparser settings of a dataset
rendered from a map (ns-siren-register's and ns-siren-finetune's). Imports nerfstudio only when writing.

Layout (nerfstudio's): OUT/<experiment>/semantic-splatfacto/<timestamp>/
    config.yml                        semantic-splatfacto, baked features only (no field)
    nerfstudio_models/step-*.ckpt     the map's Gaussians (and features)
    dataset/                          views rendered from the map (transforms.json, images)
The dataset is read with orientation/centring off and no auto-scale, so the dataparser leaves
the map's frame alone and cameras stay on the Gaussians. The whole run folder is written under
a temporary name and renamed into place.
"""

from __future__ import annotations

import datetime
import os
import shutil
from pathlib import Path
from typing import Optional

import torch
import yaml

from siren_ns.gaussians import SH_REST_SIZES, GaussianMap
from siren_ns.io.nerfstudio_dataset import write_rendered_dataset
from siren_ns.render import PinholeCameras
from siren_ns.render.view_planning import plan_views

METHOD_NAME = "semantic-splatfacto"
"""ns-train's name of the method, and the folder of its runs: OUT/<experiment>/semantic-splatfacto/<timestamp>/."""


def read_as_written(dataparser) -> None:
    """Set a NerfstudioDataParserConfig to read a rendered dataset as written: its poses are in the map's own
    frame, so no orientation, centring or scaling, and no SfM points."""
    dataparser.orientation_method, dataparser.center_method = "none", "none"
    dataparser.auto_scale_poses, dataparser.scale_factor = False, 1.0
    dataparser.load_3D_points = False


def _run_config(gmap: GaussianMap, output_dir: Path, experiment: str, timestamp: str, data: Path, n_images: int):
    from siren_ns.method.config import semantic_splatfacto_config

    cfg = semantic_splatfacto_config()
    cfg.output_dir = output_dir
    cfg.experiment_name = experiment
    cfg.timestamp = timestamp
    cfg.data = data
    dm = cfg.pipeline.datamanager
    dm.data = data
    dm.encoder = gmap.encoder or "xfeat"  # only built if the run is trained further
    dp = dm.dataparser
    read_as_written(dp)
    dp.eval_mode = "interval"
    dp.eval_interval = max(n_images, 2)  # nearly every view for training, one held out
    model = cfg.pipeline.model
    model.semantic_field = False
    model.feature_dim = 0 if gmap.features is None else gmap.features.shape[1]
    model.encoder = gmap.encoder or ""
    model.sh_degree = max(gmap.sh_degree, 1)  # degree 0 would switch splatfacto to sigmoid colours
    model.background_color = "black"
    model.num_random = 16  # placeholder Gaussians built before the checkpoint replaces them
    return cfg


def _checkpoint_state(cfg, gmap: GaussianMap, n_images: int, box: tuple) -> dict:
    from nerfstudio.data.scene_box import SceneBox
    from torch.nn import Parameter

    from siren_ns.method.model import SEMANTIC_PARAM

    model = cfg.pipeline.model.setup(
        scene_box=SceneBox(aabb=torch.stack(box).float()), num_train_data=n_images,
        metadata={}, device="cpu", grad_scaler=None, seed_points=None,
    )
    k = SH_REST_SIZES[cfg.pipeline.model.sh_degree]
    rest = torch.cat((gmap.sh_rest, gmap.sh_rest.new_zeros(len(gmap), k - gmap.sh_rest.shape[1], 3)), 1)
    params = {
        "means": gmap.means, "scales": gmap.log_scales, "quats": gmap.quats, "features_dc": gmap.sh_dc,
        "features_rest": rest, "opacities": gmap.opacity_logits,
    }
    for name, t in params.items():
        model.gauss_params[name] = Parameter(t.detach().float().cpu().contiguous())
    if gmap.features is not None:
        model.gauss_params[SEMANTIC_PARAM] = Parameter(gmap.features.detach().cpu().half(), requires_grad=False)
    return {"_model." + key: value for key, value in model.state_dict().items()}


def write_nerfstudio_run(
    gmap: GaussianMap,
    output_dir,
    experiment: str = "siren",
    cameras: Optional[PinholeCameras] = None,
    n_views: int = 24,
    width: int = 320,
    height: int = 240,
    step: int = 0,
) -> Path:
    """Write `gmap` as a semantic-splatfacto run with a rendered dataset. -> path of its config.yml"""
    gmap = gmap.detach().to("cpu")
    output_dir = Path(output_dir).resolve()
    timestamp = datetime.datetime.now().strftime("%Y-%m-%d_%H%M%S")
    run_dir = output_dir / experiment / METHOD_NAME / timestamp
    if run_dir.exists():
        raise FileExistsError(f"{run_dir} already exists")
    staging = run_dir.with_name(f".{timestamp}.tmp-{os.getpid()}")
    box = gmap.robust_box()
    if cameras is None:
        cameras = plan_views(gmap, n_views, 0, width, height)
    try:
        write_rendered_dataset(gmap, cameras, staging / "dataset", background=torch.zeros(3))
        cfg = _run_config(gmap, output_dir, experiment, timestamp, run_dir / "dataset", len(cameras))
        ckpt_dir = staging / cfg.relative_model_dir
        ckpt_dir.mkdir(parents=True)
        state = {"step": step, "pipeline": _checkpoint_state(cfg, gmap, len(cameras), box),
                 "optimizers": {}, "schedulers": {}, "scalers": {}}
        torch.save(state, ckpt_dir / f"step-{step:09d}.ckpt")
        (staging / "config.yml").write_text(yaml.dump(cfg), encoding="utf8")
        os.replace(staging, run_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return run_dir / "config.yml"
