#!/usr/bin/env python
"""The coarse stage's feature similarity pass (`mutual_top_k`): exact search against the principal-subspace
search with exact re-ranking (`--coarse.match.search-dims`), on wide features with the low-rank structure of
dense features of one scene (a latent scene code plus noise), in one run.

    .venv/bin/python scripts/bench_similarity.py                         # 2×30k, 512-d (CLIP's width)
    .venv/bin/python scripts/bench_similarity.py --n 100000 --dims 768 --device cuda
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from siren_ns.registration.match import MatchConfig  # noqa: E402
from siren_ns.registration.similarity import mutual_top_k  # noqa: E402


@dataclass
class BenchSimilarity:
    n: int = 30_000
    """Rows of each map's features (the coarse stage caps its candidates at 30k)."""
    dims: int = 512
    """Feature width."""
    latent: int = 40
    """Rank of the shared structure."""
    noise: float = 0.3
    """Norm of the per-row noise relative to the structure's."""
    k: int = MatchConfig.candidates
    """Partners per row (the coarse stage's `--coarse.match.candidates`)."""
    search_dims: int = MatchConfig.search_dims
    """Principal directions of the subspace search (`--coarse.match.search-dims`)."""
    shortlist: int = MatchConfig.shortlist
    """Shortlist of the subspace search, in multiples of k (`--coarse.match.shortlist`)."""
    check_rows: int = 3000
    """Rows whose partner sets are compared with the exact search."""
    device: str = "cpu"
    """Device of both searches."""
    seed: int = 0
    """Seed of the generated features."""


def _timed(fn, device: str):
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    out = fn()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return out, time.perf_counter() - t0


def main(args: BenchSimilarity) -> None:
    g = torch.Generator().manual_seed(args.seed)
    W = torch.randn(args.latent, args.dims, generator=g) / args.latent ** 0.5
    F = torch.randn(2 * args.n, args.latent, generator=g) @ W
    F = F + args.noise * torch.randn(F.shape, generator=g) / args.dims ** 0.5
    F = torch.nn.functional.normalize(F, dim=-1).to(args.device)
    a, b = F[:args.n], F[args.n:]
    exact, t_exact = _timed(lambda: mutual_top_k(a, b, args.k), args.device)
    sub, t_sub = _timed(lambda: mutual_top_k(a, b, args.k, search_dims=args.search_dims, shortlist=args.shortlist),
                        args.device)
    rows = min(args.check_rows, args.n)
    same = [set(x.tolist()) == set(y.tolist()) for x, y in zip(exact[0].idx[:rows].cpu(), sub[0].idx[:rows].cpu())]
    out = {"n": args.n, "dims": args.dims, "k": args.k, "search_dims": args.search_dims, "shortlist": args.shortlist,
           "device": args.device, "exact_s": round(t_exact, 2), "subspace_s": round(t_sub, 2),
           "ratio": round(t_exact / t_sub, 2), "rows_with_the_same_partners": sum(same) / rows,
           "top1_agrees": float((exact[0].idx[:, 0] == sub[0].idx[:, 0]).float().mean())}
    print(json.dumps(out))


if __name__ == "__main__":
    main(tyro.cli(BenchSimilarity))
