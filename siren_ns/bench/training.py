"""Training semantic-splatfacto through nerfstudio's own Trainer, small and fast (tests, benchmarks),
and its held-out evaluation."""

from __future__ import annotations

from pathlib import Path

from siren_ns.method.config import semantic_splatfacto_config


def small_train_config(data: Path, output_dir: Path, steps: int, cache_dir: Path, **model_overrides):
    cfg = semantic_splatfacto_config()
    cfg.machine.device_type = "cpu"
    cfg.max_num_iterations = steps
    cfg.steps_per_save = steps
    cfg.steps_per_eval_image = 10_000
    cfg.steps_per_eval_all_images = 10_000
    cfg.output_dir = output_dir
    cfg.vis = "tensorboard"
    cfg.data = data
    dm = cfg.pipeline.datamanager
    dm.data = data
    dm.feature_cache_dir = cache_dir
    dm.encoder = "xfeat"
    dm.dataparser.orientation_method = "none"
    dm.dataparser.center_method = "none"
    dm.dataparser.auto_scale_poses = False
    dm.dataparser.eval_mode = "interval"
    dm.dataparser.eval_interval = 4
    model = cfg.pipeline.model
    model.sh_degree = 1
    model.hash_log2_size = 15
    model.hash_levels = 12
    model.hash_max_res = 256
    model.semantic_pixels = 2048
    model.warmup_length = 10
    model.refine_every = 10
    model.num_downscales = 0
    for k, v in model_overrides.items():
        setattr(model, k, v)
    return cfg


def train(cfg):
    """Run nerfstudio's Trainer as ns-train does (timestamp, config.yml, setup, train)."""
    cfg.set_timestamp()
    cfg.save_config()
    trainer = cfg.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    return trainer


def heldout_metrics(trainer) -> dict:
    """Mean held-out PSNR and, for semantic-splatfacto, feature cosine (ψ at back-projected pixels vs the
    image's features) over the eval split, with per-image lists (feature entries None for other models)."""
    import torch

    model, dm = trainer.pipeline.model, trainer.pipeline.datamanager
    semantic = hasattr(dm, "eval_features")
    model.eval()
    psnr, cosine = [], []
    for i in range(len(dm.eval_dataset)):
        batch = dict(dm.cached_eval[i], **({"semantic_features": dm.eval_features[i]} if semantic else {}))
        with torch.no_grad():
            out = model.get_outputs_for_camera(dm.eval_dataset.cameras[i : i + 1].to(model.device))
            # PSNR as splatfacto's own metrics compute it, without them: they call LPIPS, which a machine
            # without its weights has not built.
            gt = model.composite_with_background(model.get_gt_img(batch["image"]), out["background"])
            psnr.append(float(model.psnr(torch.moveaxis(gt, -1, 0)[None], torch.moveaxis(out["rgb"], -1, 0)[None])))
            if semantic:
                cosine.append(float(model.semantic_cosine(out, batch)))
    return {"psnr": sum(psnr) / len(psnr), "feature_cosine": sum(cosine) / len(cosine) if cosine else None,
            "psnr_per_image": psnr, "feature_cosine_per_image": cosine or None}
