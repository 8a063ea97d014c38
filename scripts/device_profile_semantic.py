#!/usr/bin/env python
"""Profile of the semantic route of `register_pair` on one device (the demo's pair): where its seconds go.

    python scripts/device_profile_semantic.py --device cuda
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from siren_ns.bench.pairs import make_registration_pair  # noqa: E402
from siren_ns.demo import demo_pair  # noqa: E402
from siren_ns.registration.pipeline import CoarseConfig, register_pair  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    pair = make_registration_pair(demo_pair())
    cfg = CoarseConfig(device=args.device, route="semantic")
    register_pair(pair.source, pair.target, cfg)  # warm-up: kernels loaded, caches filled
    prof = cProfile.Profile()
    t = time.perf_counter()
    prof.enable()
    res = register_pair(pair.source, pair.target, cfg)
    if args.device.startswith("cuda"):
        torch.cuda.synchronize()
    prof.disable()
    wall = time.perf_counter() - t
    st = pstats.Stats(prof)
    st.sort_stats("tottime").print_stats(25)
    st.sort_stats("cumulative").print_stats("siren_ns", 30)
    print(f"semantic route on {args.device}: {wall:.2f} s; seconds {getattr(res, 'seconds', None)}")


if __name__ == "__main__":
    main()
