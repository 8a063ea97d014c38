"""Slow: semantic-splatfacto on the real fox capture at 1/8 resolution, CPU, capped iterations.

    ./scripts/test.sh -m slow -s tests/test_fox_slow.py
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest
import torch

from siren_ns.images import psnr as psnr_of
from siren_ns.bench.training import heldout_metrics, small_train_config, train

FOX = Path(os.environ.get("SIREN_FOX_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "fox"))
STEPS = int(os.environ.get("SIREN_FOX_STEPS", "400"))


@pytest.mark.slow
def test_fox_images8_heldout_psnr_and_feature_cosine(tmp_path):
    if not (FOX / "transforms.json").is_file():
        pytest.skip(f"fox capture not found at {FOX} (set SIREN_FOX_DATA)")
    data = tmp_path / "fox"
    data.mkdir()
    shutil.copy(FOX / "transforms.json", data / "transforms.json")
    shutil.copytree(FOX / "images_8", data / "images_8")
    cfg = small_train_config(data, tmp_path / "runs", steps=STEPS, cache_dir=tmp_path / "cache",
                            sh_degree=3, random_init=True, num_random=5000, random_scale=1.5,
                            # No densification: on 2 cores a random-init map's overdraw makes
                            # splatfacto's growth phase take seconds per step.
                            warmup_length=10 * STEPS, num_downscales=0, hash_log2_size=17,
                            hash_levels=16, hash_max_res=1024)
    dp = cfg.pipeline.datamanager.dataparser
    dp.downscale_factor = 8
    dp.orientation_method, dp.center_method, dp.auto_scale_poses = "up", "poses", True  # nerfstudio's defaults
    dp.eval_mode, dp.eval_interval = "interval", 8
    t0 = time.perf_counter()
    trainer = train(cfg)
    seconds = time.perf_counter() - t0
    m = heldout_metrics(trainer)
    psnr = torch.tensor(m["psnr_per_image"])
    # Baselines: each held-out image predicted by the mean training colour, and every feature by
    # the mean training feature.
    dm = trainer.pipeline.datamanager
    mean_rgb = torch.stack([d["image"].float().mean((0, 1)) for d in dm.cached_train]).mean(0) / 255
    base_psnr = torch.tensor([psnr_of(mean_rgb.expand_as(d["image"]), d["image"].float() / 255) for d in dm.cached_eval])
    feats = torch.cat([f.float().reshape(-1, f.shape[-1]) for f in dm.train_features])
    mean_dir = torch.nn.functional.normalize(feats.mean(0), dim=0)
    base_cos = torch.stack([(f.float().reshape(-1, f.shape[-1]) @ mean_dir).mean() for f in dm.eval_features]).mean()
    report = {"steps": STEPS, "train_seconds": seconds, "gaussians": trainer.pipeline.model.num_points,
              "heldout_psnr_mean": psnr.mean().item(), "heldout_psnr_std": psnr.std().item(),
              "heldout_feature_cosine_mean": m["feature_cosine"], "n_eval": len(psnr),
              "baseline_psnr_mean_colour": base_psnr.mean().item(), "baseline_cosine_mean_feature": base_cos.item()}
    print(json.dumps(report, indent=2))
    assert psnr.mean() > base_psnr.mean() + 1 and m["feature_cosine"] > base_cos + 0.01
