#!/usr/bin/env python
"""Should the semantic loss move the Gaussians? Trains semantic-splatfacto on a generated scene with
`semantic_moves_geometry` off and on (same seed and steps, CPU, xfeat features) and reports the
held-out feature cosine (ψ at back-projected pixels vs the image's features) and held-out PSNR.

    .venv/bin/python scripts/ablate_semantic_geometry.py --steps 150
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

from siren_ns.bench.datasets import make_synthetic_dataset
from siren_ns.bench.synthetic import SceneConfig
from siren_ns.bench.training import heldout_metrics, small_train_config, train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for seed in args.seeds:
            data = make_synthetic_dataset(tmp / f"data{seed}", SceneConfig(seed=seed, n_gaussians=6000), n_views=16,
                                          width=128, height=96, n_seed_points=1500).parent
            for moves in (False, True):
                torch.manual_seed(seed)
                cfg = small_train_config(data, tmp / f"runs{seed}{moves}", steps=args.steps, cache_dir=tmp / "cache",
                                        semantic_moves_geometry=moves)
                m = heldout_metrics(train(cfg))
                rows.append({"seed": seed, "semantic_moves_geometry": moves, "feature_cosine": m["feature_cosine"], "psnr": m["psnr"]})
    print(json.dumps(rows, indent=2))
    print("| semantic_moves_geometry | held-out feature cosine | held-out PSNR (dB) |")
    print("|---|---:|---:|")
    for moves in (False, True):
        sel = [r for r in rows if r["semantic_moves_geometry"] == moves]
        print(f"| {moves} | {sum(r['feature_cosine'] for r in sel) / len(sel):.4f} | "
              f"{sum(r['psnr'] for r in sel) / len(sel):.2f} |")


if __name__ == "__main__":
    main()
