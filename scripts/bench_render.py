#!/usr/bin/env python
"""Forward+backward time of `rasterize` at 10k/100k Gaussians (mean projected 3σ radius ≈ 8 px)
and 128²/256² images. CPU: our pure-torch path; CUDA: gsplat (and our torch path for reference).

    .venv/bin/python scripts/bench_render.py                # CPU
    python scripts/bench_render.py --device cuda            # GPU machine: gsplat + torch path
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

from siren_ns.render import rasterize
from siren_ns.render.rasterize import _project


def make_scene(n: int, size: int, radius_px: float, device: str, seed: int = 0):
    """n Gaussians filling the view of one camera at the origin (looking +z), depths 2..4,
    world sizes set so that the projected 3σ radius averages about `radius_px`."""
    g = torch.Generator().manual_seed(seed)
    f = size / (2 * torch.tan(torch.deg2rad(torch.tensor(30.0)))).item()  # 60° field of view
    z = 2 + 2 * torch.rand(n, generator=g)
    xy = (torch.rand(n, 2, generator=g) * 2 - 1) * (size / 2) / f * z[:, None]
    means = torch.cat((xy, z[:, None]), -1)
    sigma = (radius_px / 3) * z / f  # 3σ_px = 3 σ f / z
    scales = sigma[:, None] * torch.exp(0.2 * torch.randn(n, 3, generator=g))
    quats = torch.randn(n, 4, generator=g)
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])[None]
    viewmats = torch.eye(4)[None]
    # The largest axis, the eps2d blur and ceil() widen the radius: calibrate on the real projection.
    for _ in range(3):
        radii = _project(means, torch.nn.functional.normalize(quats, dim=-1), scales, viewmats, K, size, size, 0.3, 0.01, 1e10)[0]
        scales = scales * radius_px / radii[radii > 0].float().mean()
    opacities = torch.sigmoid(torch.randn(n, generator=g))
    sh = torch.randn(n, 16, 3, generator=g) * 0.3
    target = torch.rand(1, size, size, 3, generator=g)
    return [t.to(device) for t in (means, quats, scales, opacities, sh, viewmats, K, target)]


def time_one(n, size, backend, device, repeats, radius_px=8.0):
    means, quats, scales, opacities, sh, viewmats, K, target = make_scene(n, size, radius_px, device)
    params = [t.clone().requires_grad_() for t in (means, quats, scales, opacities, sh)]

    def step():
        out = rasterize(*params, viewmats, K, size, size, sh_degree=3, backend=backend)
        loss = (out.rgb - target).abs().mean() + out.depth.mean() * 1e-3
        loss.backward()
        for p in params:
            p.grad = None
        return out

    out = step()  # warm-up (and gsplat's JIT compile)
    times = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        step()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    radii = out.info["radii"]
    radii = radii[radii > 0].float()
    return {
        "n": n, "size": size, "backend": backend, "device": device,
        "seconds": statistics.median(times), "mean_radius_px": radii.mean().item(),
        "coverage": out.alpha.mean().item(),
    }


def device_name(device: str) -> str:
    if device == "cuda":
        return torch.cuda.get_device_name()
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--backends", nargs="+", default=None, help="default: torch on CPU; gsplat and torch on CUDA")
    ap.add_argument("--counts", nargs="+", type=int, default=[10_000, 100_000])
    ap.add_argument("--sizes", nargs="+", type=int, default=[128, 256])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", help="also write the results to this file")
    args = ap.parse_args()
    backends = args.backends or (["gsplat", "torch"] if args.device == "cuda" else ["torch"])
    rows = [time_one(n, s, b, args.device, args.repeats) for b in backends for n in args.counts for s in args.sizes]
    print(f"device: {device_name(args.device)}; torch {torch.__version__}; median of {args.repeats}, forward+backward")
    print("| backend | Gaussians | image | mean 3σ radius (px) | coverage | fwd+bwd (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['backend']} | {r['n']:,} | {r['size']}² | {r['mean_radius_px']:.1f} | {r['coverage']:.2f} | {r['seconds']:.4f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device_name(args.device), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
