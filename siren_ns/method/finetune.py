"""Continuing a semantic-splatfacto run's training on another dataset (ns-siren-finetune): the run's own
TrainerConfig with its data, checkpoint, output folder and length replaced, trained by nerfstudio's Trainer.

The result is an ordinary nerfstudio run (config.yml, nerfstudio_models/step-*.ckpt, dataparser_transforms.json)
that ns-viewer, ns-export and `siren_ns.io.read_map` open, and that can itself be continued the same way.
"""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

from siren_ns.method.config import semantic_splatfacto_config  # noqa: F401 - registers torch's safe globals
from siren_ns.method.datamanager import SemanticDatamanagerConfig
from siren_ns.method.run_format import METHOD_NAME, read_as_written


def load_trainer_config(config_path: Path):
    """A run's config.yml as nerfstudio's TrainerConfig, read the way nerfstudio's eval_setup reads it (a YAML
    loader that builds nerfstudio's config classes: call it on runs you trust, such as ns-siren-register's).
    Raises ValueError (one line) when the file is no semantic-splatfacto run config."""
    from nerfstudio.engine.trainer import TrainerConfig

    try:
        cfg = yaml.load(Path(config_path).read_text(encoding="utf-8"), Loader=yaml.Loader)  # noqa: S506 - as ns-viewer
    except (OSError, UnicodeDecodeError, yaml.YAMLError, ImportError, AttributeError, TypeError) as e:
        raise ValueError(f"cannot load the run config ({type(e).__name__}: {' '.join(str(e).split())[:200]})") from None
    if not isinstance(cfg, TrainerConfig):
        raise ValueError(f"not a nerfstudio TrainerConfig (a {type(cfg).__name__})")
    if cfg.method_name != METHOD_NAME:
        raise ValueError(f"a {cfg.method_name} run, expected {METHOD_NAME}")
    return cfg


def finetune_config(base, *, data: Path, checkpoint: Path, output_dir: Path, experiment: str,
                    timestamp: str, iterations: int, device: str, vis: str = "tensorboard", seed: int = 0,
                    steps_per_save: int = 2000, save_only_latest_checkpoint: bool = True,
                    densify: bool = False, start_step: int = 0):
    """A copy of `base` (a TrainerConfig) that continues its run from `checkpoint` (a step-*.ckpt) for
    `iterations` steps on the dataset at `data`, into OUTPUT_DIR/EXPERIMENT/semantic-splatfacto/TIMESTAMP/.
    The checkpoint is named by `load_checkpoint`, not `load_dir`/`load_step`: eval_setup (ns-viewer, ns-export)
    reads the saved config's `load_step` as a step of the new run's own checkpoints.

    What changes besides paths and length:
    - the dataset is read as written (no orientation, centring or scaling: its poses are in the map's frame),
      depth files in their own units, every view for training (eval_mode "all");
    - the datamanager serves no encoder features (`semantic_targets` off): a fused map carries baked ones;
    - the model's from-scratch warm-ups are off: no downscaled images at first (num_downscales 0), and every
      SH degree from the first steps (sh_degree_interval 1), since the map is trained already;
    - unless `densify`, splatfacto's refinement is off (no split, clone, cull or opacity reset): the map's
      Gaussians are optimised as they are (`start_step`: the checkpoint's, for the reset schedule); with it,
      its screen-size rules are off.
    """
    cfg = copy.deepcopy(base)
    data = Path(data)
    cfg.data = data
    dm = cfg.pipeline.datamanager
    dm.data = data
    if isinstance(dm, SemanticDatamanagerConfig):
        dm.semantic_targets = False
    dp = dm.dataparser
    dp.data = data
    read_as_written(dp)
    dp.downscale_factor = 1
    dp.depth_unit_scale_factor = 1.0
    dp.eval_mode = "all"
    model = cfg.pipeline.model
    model.num_downscales = 0
    model.sh_degree_interval = 1
    if densify:
        # splatfacto's screen-size rules (split every Gaussian over 5 % of the image, cull over 15 %) belong to a
        # new map's first steps; on a trained map they split its large Gaussians wholesale.
        model.stop_screen_size_at = 0
    else:  # no split, clone or cull, and no opacity reset before the run ends
        model.stop_split_at = 0
        model.reset_alpha_every = max(model.reset_alpha_every, (start_step + iterations) // model.refine_every + 2)
    cfg.load_dir, cfg.load_step, cfg.load_checkpoint, cfg.load_config = None, None, Path(checkpoint), None
    cfg.max_num_iterations = int(iterations)
    cfg.steps_per_save = int(steps_per_save)
    cfg.save_only_latest_checkpoint = bool(save_only_latest_checkpoint)
    cfg.output_dir, cfg.experiment_name, cfg.timestamp = Path(output_dir), experiment, timestamp
    cfg.machine.device_type = device
    cfg.machine.num_devices, cfg.machine.num_machines = 1, 1
    cfg.machine.seed = int(seed)
    cfg.vis = vis
    cfg.viewer.quit_on_train_completion = True
    return cfg


def train(cfg):
    """Train as ns-train does for one device: seeds, config.yml into the run folder, setup, train. -> the Trainer"""
    import random

    import numpy as np
    import torch

    random.seed(cfg.machine.seed)
    np.random.seed(cfg.machine.seed)
    torch.manual_seed(cfg.machine.seed)
    cfg.save_config()
    trainer = cfg.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    return trainer
