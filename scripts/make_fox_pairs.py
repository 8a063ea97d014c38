#!/usr/bin/env python
"""Build real registration pairs from the fox capture (see siren_ns/bench/fox_pairs.py).

    .venv/bin/python scripts/make_fox_pairs.py --out bench_out/fox_pairs                     # CPU, no shared photos
    .venv/bin/python scripts/make_fox_pairs.py --out bench_out/fox_pairs --shared-frames 14
    .venv/bin/python scripts/make_fox_pairs.py --out DIR --gpu                                # CUDA preset
    .venv/bin/python scripts/make_fox_pairs.py --out bench_out/fox_pairs --register           # also register and score

Writes DIR/<name>/{data_target,data_source,runs,source_plain.ply,pair.json}; pair.json holds the runs'
config.yml paths and the ground truth T_target_source_data_frames (Sim3.to_dict).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from siren_ns.bench.fox_pairs import FoxPairConfig, build_pair, gpu_preset, read_pair, register  # noqa: E402
from siren_ns.io.atomic import write_text_atomic  # noqa: E402


@dataclass
class MakeFoxPairs(FoxPairConfig):
    """Build one fox registration pair (two trained runs with a known Sim(3) between their data frames)."""

    gpu: bool = False
    """GPU preset: CUDA, images_4, 5000 steps, densification and pose normalisation on, for the options left
    at their defaults (--gpu --steps 3000 keeps 3000)."""
    register: bool = False
    """Then run ns-siren-register on the two runs and on the plain .ply, scored against the ground truth
    into <pair>/registration.json."""
    reuse: bool = False
    """Skip training when <pair>/pair.json exists (register an existing pair)."""


def main(args: MakeFoxPairs) -> None:
    cfg = FoxPairConfig(**{k: getattr(args, k) for k in FoxPairConfig.__dataclass_fields__})
    if args.gpu:
        preset, default = gpu_preset(cfg), FoxPairConfig()
        # the preset fills only what was left at its default
        cfg = replace(cfg, **{k: getattr(preset, k) for k in ("device", "downscale", "steps", "densify", "normalise")
                              if getattr(cfg, k) == getattr(default, k)})
    root = Path(cfg.out) / (cfg.name or ("split" if cfg.shared_frames == 0 else f"shared{cfg.shared_frames}"))
    pair = read_pair(root) if args.reuse and (root / "pair.json").is_file() else build_pair(cfg)
    print(f"pair: {pair.root / 'pair.json'}")
    print(f"  target {pair.target_config}  ({pair.info['target']['train_seconds']} s, "
          f"{pair.info['target']['gaussians']} Gaussians)")
    print(f"  source {pair.source_config}  ({pair.info['source']['train_seconds']} s, "
          f"{pair.info['source']['gaussians']} Gaussians)")
    if pair.info.get("reference"):
        r = pair.info["reference"]
        print(f"  reference {r['config']}  ({r['train_seconds']} s, {r['gaussians']} Gaussians, "
              f"{len(pair.info['heldout_frames'])} photos held out)")
    if not args.register:
        return
    results = {}
    for kind in ("run", "ply") if pair.source_plain_ply else ("run",):
        r = register(pair, pair.root / f"registration_{kind}", source=kind)
        results[kind] = r
        if r["returncode"] != 0 or "RE_deg" not in r:
            print(f"  {kind}: ns-siren-register failed (exit {r['returncode']}):\n{r['log']}")
            continue
        print(f"  {kind}: RE {r['RE_deg']:.3f}°  TE {r['TE_pct']:.3f} %  SE {r['SE_pct']:.3f} %  "
              f"trusted {r['trusted']}  inliers {r['inlier_fraction']}  coverage {r['coverage_fraction']}  "
              f"route {r['route']}  ({r['wall_seconds']} s)")
    write_text_atomic(pair.root / "registration.json", json.dumps(results, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main(tyro.cli(MakeFoxPairs))
