#!/usr/bin/env python
"""Fusion with and without `--fusion.dedupe-radius` on generated pairs, at the true transform: PSNR of the fused
map's renders against a reference of the whole scene (uncropped, crisp, no floaters, twice the target's density)
from views around the overlap, where both maps draw the same surfaces.

    .venv/bin/python scripts/bench_dedupe.py --suites easy hard --seeds 5
"""

from __future__ import annotations

import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from siren_ns.bench.pairs import SUITES, make_registration_pair, scene_reference  # noqa: E402
from siren_ns.images import psnr  # noqa: E402
from siren_ns.registration.fuse import FuseConfig, fuse  # noqa: E402
from siren_ns.registration.verify import overlap_views  # noqa: E402
from siren_ns.render import render_map  # noqa: E402


@dataclass
class BenchDedupe:
    suites: tuple[str, ...] = ("easy", "hard")
    """Generated suites (`siren_ns.bench.pairs.SUITES`)."""
    seeds: int = 5
    """Seeds per suite."""
    radii: tuple[float, ...] = (0.0, 0.005)
    """Dedupe radii compared (fractions of the target's robust extent); 0 keeps both maps whole."""
    views: int = 12
    """Views around the overlap."""
    size: tuple[int, int] = (160, 120)
    """Width and height of each view."""


def main(args: BenchDedupe) -> None:
    rows = {}
    for suite in args.suites:
        for seed in range(args.seeds):
            cfg = SUITES[suite](seed)
            pair = make_registration_pair(cfg)
            reference = scene_reference(cfg, pair)
            focus = pair.T_target_source.apply(pair.source.means[pair.source_in_overlap].double())
            cams = overlap_views(focus, args.views, args.size[0], args.size[1], 1.25)[0]
            with torch.no_grad():
                ref = render_map(reference, cams).rgb
                for r in args.radii:
                    fused, dropped = fuse(pair.target, pair.source, pair.T_target_source, FuseConfig(dedupe_radius=r))
                    value = psnr(render_map(fused, cams).rgb, ref)
                    rows.setdefault((suite, r), []).append(value)
                    print(f"[{suite} seed {seed}] dedupe {r}: {len(fused):,} Gaussians ({dropped:,} dropped), "
                          f"PSNR {value:.2f} dB", flush=True)
    print("\n| suite | dedupe radius | PSNR dB, mean ± sd over seeds | per seed |\n|---|---|---|---|")
    for (suite, r), v in rows.items():
        print(f"| {suite} | {r} | {statistics.mean(v):.2f} ± {statistics.pstdev(v):.2f} | "
              f"{', '.join(f'{x:.2f}' for x in v)} |")


if __name__ == "__main__":
    main(tyro.cli(BenchDedupe))
