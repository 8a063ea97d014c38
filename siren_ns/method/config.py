"""The `semantic-splatfacto` method, registered with nerfstudio through the
`nerfstudio.method_configs` entry point (see pyproject.toml)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Type

import torch
from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from siren_ns.method.datamanager import SemanticDatamanagerConfig
from siren_ns.method.model import SemanticSplatfactoModelConfig
from siren_ns.io.nerfstudio_run import register_safe_globals
from siren_ns.method.run_format import METHOD_NAME

MAX_STEPS = 30000


@dataclass
class AdamConfig(AdamOptimizerConfig):
    """nerfstudio's Adam config plus torch's fused implementation."""

    _target: Type = torch.optim.Adam
    fused: bool = False
    """Where every parameter is on CUDA, update them all in one fused kernel per step: no temporary
    copy of the second moment's square root (for the semantic field's hash table, as large as the
    table), and fewer launches. Ignored elsewhere."""

    def setup(self, params) -> torch.optim.Optimizer:
        kwargs = vars(self).copy()
        kwargs.pop("_target")
        kwargs.pop("max_norm")
        params = list(params)
        kwargs["fused"] = bool(self.fused) and all(p.is_cuda for p in params)
        return self._target(params, **kwargs)

register_safe_globals()  # so that ns-viewer / ns-export load checkpoints under torch's weights_only default


def _adam(lr: float, final: float | None = None, warmup: int = 0, fused: bool | None = None):
    scheduler = None if final is None else ExponentialDecaySchedulerConfig(
        lr_final=final, max_steps=MAX_STEPS, warmup_steps=warmup, lr_pre_warmup=0)
    optimizer = AdamOptimizerConfig(lr=lr, eps=1e-15) if fused is None else AdamConfig(lr=lr, eps=1e-15, fused=fused)
    return {"optimizer": optimizer, "scheduler": scheduler}


def semantic_splatfacto_config() -> TrainerConfig:
    # splatfacto's published schedule and learning rates, plus the semantic field's own group.
    return TrainerConfig(
        method_name=METHOD_NAME,
        steps_per_eval_image=100,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=1000,
        max_num_iterations=MAX_STEPS,
        mixed_precision=False,
        machine=MachineConfig(device_type="cuda" if torch.cuda.is_available() else "cpu"),
        pipeline=VanillaPipelineConfig(
            datamanager=SemanticDatamanagerConfig(
                dataparser=NerfstudioDataParserConfig(load_3D_points=True), cache_images_type="uint8",
            ),
            model=SemanticSplatfactoModelConfig(),
        ),
        optimizers={
            "means": _adam(1.6e-4, 1.6e-6),
            "features_dc": _adam(0.0025),
            "features_rest": _adam(0.0025 / 20),
            "opacities": _adam(0.05),
            "scales": _adam(0.005),
            "quats": _adam(0.001),
            "camera_opt": _adam(1e-4, 5e-7, warmup=1000),
            "bilateral_grid": _adam(2e-3, 1e-4, warmup=1000),
            "semantic_field": _adam(1e-2, 1e-3, fused=False),
            # Baked features are not trained, but gsplat's densification updates every Gaussian
            # attribute through its optimizer, so they get one that never steps (no gradient).
            "semantic_features": _adam(0.0),
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )


semantic_splatfacto = MethodSpecification(
    config=semantic_splatfacto_config(),
    description="splatfacto Gaussians with a hash-grid semantic field trained on 2D encoder features (SIREN §1)",
)
