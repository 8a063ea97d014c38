"""Finetuning a fused map on views rendered from each of its submaps (SIREN.md §5): no real images needed.

`views` plans cameras around a submap in its own frame, `dataset` renders them and writes one nerfstudio
dataset with every pose moved into the fused frame; `siren_ns.method.finetune` continues the fused run's
training on it with nerfstudio's Trainer (ns-siren-finetune, `siren_ns.cli.finetune`).
"""

from siren_ns.finetune.dataset import DatasetSummary, SubmapViews, write_finetune_dataset
from siren_ns.finetune.views import ViewPlanConfig, plan_submap_views, random_views

__all__ = ["DatasetSummary", "SubmapViews", "ViewPlanConfig", "plan_submap_views", "random_views",
           "write_finetune_dataset"]
