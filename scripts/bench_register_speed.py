#!/usr/bin/env python
"""Registration speed: per-stage seconds and peak memory of `register_pair` on generated pairs of a given
size (the demo's scene, scaled), with and without the fine stage, against a baseline in the same run.

    .venv/bin/python scripts/bench_register_speed.py                              # the demo's pair (2×27k)
    .venv/bin/python scripts/bench_register_speed.py --gaussians 30000 110000 --no-fine
    .venv/bin/python scripts/bench_register_speed.py --device cuda                # renders on the GPU

--baseline scores RANSAC's hypotheses with the direct residuals (‖sRp + t − q‖ per pair, what the code did
before 2026-12-18) in a second run of each pair, so the table gives the ratio measured on the same machine.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from siren_ns.bench.pairs import make_registration_pair  # noqa: E402
from siren_ns.demo import demo_pair  # noqa: E402
from siren_ns.geometry.metrics import rotation_error_deg  # noqa: E402
from siren_ns.io.atomic import write_text_atomic  # noqa: E402
from siren_ns.registration import ransac  # noqa: E402
from siren_ns.registration.fine import FineConfig  # noqa: E402
from siren_ns.registration.pipeline import CoarseConfig, register_pair  # noqa: E402


@dataclass
class BenchRegisterSpeed:
    gaussians: tuple[int, ...] = (30_000,)
    """Gaussians of the generated scene each pair is cut from (30k: the demo's pair, 2×27k after cropping)."""
    fine: bool = True
    """Include the fine stage (its defaults)."""
    device: str = "cpu"
    """The fine stage's render device."""
    baseline: bool = True
    """Also time each pair with the direct RANSAC residuals."""
    json: Optional[Path] = None
    """Write the results here too."""


def _direct_squared(s, R, t, p, q):
    return ransac._residuals(s, R, t, p, q) ** 2


def _time_one(pair, args: BenchRegisterSpeed) -> dict:
    fine = dataclasses.replace(FineConfig(), device=args.device) if args.fine else None
    if args.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    res = register_pair(pair.source, pair.target, CoarseConfig(), fine=fine)
    out = {"seconds": {k: round(v, 2) for k, v in res.seconds.items()}, "wall": round(time.perf_counter() - t0, 2),
           "RE_deg": rotation_error_deg(res.T_target_source.R, pair.T_target_source.R), "trusted": res.trusted,
           "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024}
    if args.device == "cuda":
        out["peak_cuda_mib"] = torch.cuda.max_memory_allocated() // 2**20
    return out


def main(args: BenchRegisterSpeed) -> None:
    rows = []
    for n in args.gaussians:
        cfg = demo_pair()
        pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=n)))
        if args.baseline:  # a discarded first run: the first registration in a process is slower in every stage
            _time_one(pair, args)
        row = {"gaussians": [len(pair.source), len(pair.target)], "shipped": _time_one(pair, args)}
        if args.baseline:
            shipped = ransac.squared_residuals
            ransac.squared_residuals = _direct_squared
            try:
                row["baseline"] = _time_one(pair, args)
            finally:
                ransac.squared_residuals = shipped
        rows.append(row)
        print(json.dumps(row))
    print("\n| Gaussians | stage | shipped (s) | baseline (s) | ratio |\n|---|---|---|---|---|")
    for row in rows:
        size = "×".join(f"{g // 1000}k" for g in row["gaussians"])
        for stage, v in row["shipped"]["seconds"].items():
            b = row.get("baseline", {}).get("seconds", {}).get(stage)
            ratio = f"{b / v:.2f}x" if b and v else ""
            print(f"| {size} | {stage} | {v:.2f} | {'' if b is None else f'{b:.2f}'} | {ratio} |")
        print(f"| {size} | peak RSS | {row['shipped']['peak_rss_mib']} MiB | | |")
    if args.json:
        write_text_atomic(args.json, json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main(tyro.cli(BenchRegisterSpeed))
