#!/usr/bin/env python
"""Registration speed: per-stage seconds and peak memory of `register_pair` on generated pairs of a given
size (the demo's scene, scaled), with and without the fine stage, against a baseline in the same run.

    .venv/bin/python scripts/bench_register_speed.py                              # the demo's pair (2×27k)
    .venv/bin/python scripts/bench_register_speed.py --gaussians 30000 110000 --no-fine
    .venv/bin/python scripts/bench_register_speed.py --device cuda --baseline cpu # GPU against CPU
    .venv/bin/python scripts/bench_register_speed.py --device cuda --gaussians 110000 --pairs 7 --baseline none

--baseline residuals scores RANSAC's hypotheses with the direct residuals (‖sRp + t − q‖ per pair, what the
code did before 2026-12-18) in a second run of each pair; --baseline cpu runs each pair on the CPU too
(same seed, so the same hypotheses): the table gives the ratio measured on the same machine. --pairs K
registers K pairs of one size (seeds 0..K-1): eight maps registered to the first are seven such pairs.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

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
    """Device of the whole registration (coarse and fine stage)."""
    baseline: Literal["residuals", "cpu", "none"] = "residuals"
    """Also time each pair with the direct RANSAC residuals, or on the CPU."""
    pairs: int = 1
    """Pairs of each size (seeds 0..pairs-1); the totals are summed."""
    route: Literal["auto", "semantic", "geometric"] = "auto"
    """The coarse stage's route (semantic where open3d, which FPFH needs, is missing)."""
    json: Optional[Path] = None
    """Write the results here too."""


def _direct_squared(s, R, t, p, q):
    return ransac._residuals(s, R, t, p, q) ** 2


def _time_one(pair, args: BenchRegisterSpeed, device: str) -> dict:
    fine = dataclasses.replace(FineConfig(), device=device) if args.fine else None
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    res = register_pair(pair.source, pair.target, CoarseConfig(device=device, route=args.route), fine=fine)
    out = {"seconds": {k: round(v, 2) for k, v in res.seconds.items()}, "wall": round(time.perf_counter() - t0, 2),
           "RE_deg": rotation_error_deg(res.T_target_source.R, pair.T_target_source.R), "trusted": res.trusted,
           "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024}
    if device.startswith("cuda"):
        out["peak_cuda_mib"] = torch.cuda.max_memory_allocated() // 2**20
    return out


def _baseline(pair, args: BenchRegisterSpeed) -> dict:
    if args.baseline == "cpu":
        return _time_one(pair, args, "cpu")
    shipped = ransac.squared_residuals
    ransac.squared_residuals = _direct_squared
    try:
        return _time_one(pair, args, args.device)
    finally:
        ransac.squared_residuals = shipped


def _summed(runs: list[dict]) -> dict:
    """Several pairs' timings as one: seconds summed per stage, the worst RE, all trusted or not."""
    if len(runs) == 1:
        return runs[0]
    seconds: dict[str, float] = {}
    for r in runs:
        for k, v in r["seconds"].items():
            seconds[k] = round(seconds.get(k, 0.0) + v, 2)
    out = {"seconds": seconds, "wall": round(sum(r["wall"] for r in runs), 2),
           "RE_deg": max(r["RE_deg"] for r in runs), "trusted": all(r["trusted"] for r in runs),
           "peak_rss_mib": max(r["peak_rss_mib"] for r in runs), "pairs": runs}
    if "peak_cuda_mib" in runs[0]:
        out["peak_cuda_mib"] = max(r["peak_cuda_mib"] for r in runs)
    return out


def main(args: BenchRegisterSpeed) -> None:
    rows = []
    warm = False
    for n in args.gaussians:
        cfg = demo_pair()
        shipped, base, sizes = [], [], []
        for seed in range(args.pairs):
            pair = make_registration_pair(dataclasses.replace(
                cfg, seed=cfg.seed + seed, scene=dataclasses.replace(cfg.scene, n_gaussians=n, seed=cfg.scene.seed + seed)))
            if not warm:  # a discarded first run: the first registration in a process is slower in every stage
                _time_one(pair, args, args.device)
                warm = True
            sizes.append([len(pair.source), len(pair.target)])
            shipped.append(_time_one(pair, args, args.device))
            if args.baseline != "none":
                base.append(_baseline(pair, args))
        row = {"gaussians": sizes[0], "pairs": len(sizes), "device": args.device, "shipped": _summed(shipped)}
        if base:
            row["baseline"], row["baseline_kind"] = _summed(base), args.baseline
        rows.append(row)
        print(json.dumps(row))
    print("\n| Gaussians | stage | shipped (s) | baseline (s) | ratio |\n|---|---|---|---|---|")
    for row in rows:
        size = "×".join(f"{g // 1000}k" for g in row["gaussians"]) + (f", {row['pairs']} pairs" if row["pairs"] > 1 else "")
        for stage, v in row["shipped"]["seconds"].items():
            b = row.get("baseline", {}).get("seconds", {}).get(stage)
            ratio = f"{b / v:.2f}x" if b and v else ""
            print(f"| {size} | {stage} | {v:.2f} | {'' if b is None else f'{b:.2f}'} | {ratio} |")
        print(f"| {size} | peak RSS | {row['shipped']['peak_rss_mib']} MiB | | |")
        if "peak_cuda_mib" in row["shipped"]:
            print(f"| {size} | peak CUDA memory | {row['shipped']['peak_cuda_mib']} MiB | | |")
    if args.json:
        write_text_atomic(args.json, json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main(tyro.cli(BenchRegisterSpeed))
