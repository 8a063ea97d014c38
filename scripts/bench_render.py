#!/usr/bin/env python
"""Forward+backward time of `rasterize` at 10k/100k Gaussians (mean projected 3σ radius ≈ 8 px)
and 128²/256² images. CPU: our pure-torch path; CUDA: gsplat (and our torch path for reference).

    .venv/bin/python scripts/bench_render.py                # CPU
    python scripts/bench_render.py --device cuda            # GPU machine: gsplat + torch path
    .venv/bin/python scripts/bench_render.py --baseline-rev 69cb3ac --forward-only

--baseline-rev REV times our torch path against the compositing (`siren_ns/render/cpu.py`) of git revision
REV in the same process, alternating the two step by step, so that a host whose speed drifts between runs
still gives a fair ratio (the median of the per-pair ratios).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


def compositing_at(rev: str):
    """The module `siren_ns/render/cpu.py` as it was at git revision `rev`."""
    root = Path(__file__).resolve().parents[1]
    src = subprocess.run(["git", "-C", str(root), "show", f"{rev}:siren_ns/render/cpu.py"], check=True,
                         capture_output=True, text=True).stdout
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location(f"cpu_at_{rev}", f.name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    Path(f.name).unlink()
    return module


@contextlib.contextmanager
def compositing(module):
    """`rasterize`'s torch path composites with `module` (None: the shipped one) inside the block."""
    rast = sys.modules["siren_ns.render.rasterize"]
    shipped = rast.cpu
    rast.cpu = module or shipped
    try:
        yield
    finally:
        rast.cpu = shipped


def _timed(step, device) -> float:
    if device == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    step()
    if device == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t0


def time_one(n, size, backend, device, repeats, radius_px=8.0, forward_only=False, baseline=None):
    means, quats, scales, opacities, sh, viewmats, K, target = make_scene(n, size, radius_px, device)
    params = [t.clone().requires_grad_(not forward_only) for t in (means, quats, scales, opacities, sh)]

    def step():
        with torch.set_grad_enabled(not forward_only):
            out = rasterize(*params, viewmats, K, size, size, sh_degree=3, backend=backend)
            if not forward_only:
                loss = (out.rgb - target).abs().mean() + out.depth.mean() * 1e-3
                loss.backward()
                for p in params:
                    p.grad = None
        return out

    out = step()  # warm-up (and gsplat's JIT compile)
    times, base_times = [], []
    for i in range(repeats):
        if baseline is None:
            times.append(_timed(step, device))
            continue
        pair = {}
        for which in (("baseline", "shipped") if i % 2 == 0 else ("shipped", "baseline")):  # alternate the order
            with compositing(baseline if which == "baseline" else None):
                pair[which] = _timed(step, device)
        times.append(pair["shipped"])
        base_times.append(pair["baseline"])
    radii = out.info["radii"]
    radii = radii[radii > 0].float()
    row = {
        "n": n, "size": size, "backend": backend, "device": device,
        "seconds": statistics.median(times), "mean_radius_px": radii.mean().item(),
        "coverage": out.alpha.mean().item(),
    }
    if base_times:
        row["baseline_seconds"] = statistics.median(base_times)
        row["ratio"] = statistics.median(b / t for b, t in zip(base_times, times))
    return row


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
    ap.add_argument("--forward-only", action="store_true", help="time renders without the backward pass")
    ap.add_argument("--baseline-rev", help="also time the torch path with the compositing of this git revision")
    ap.add_argument("--json", help="also write the results to this file")
    args = ap.parse_args()
    backends = args.backends or (["gsplat", "torch"] if args.device == "cuda" else ["torch"])
    baseline = compositing_at(args.baseline_rev) if args.baseline_rev else None
    rows = [time_one(n, s, b, args.device, args.repeats, forward_only=args.forward_only,
                     baseline=baseline if b == "torch" else None)
            for b in backends for n in args.counts for s in args.sizes]
    what = "forward" if args.forward_only else "fwd+bwd"
    print(f"device: {device_name(args.device)}; torch {torch.__version__}; median of {args.repeats}, {what}")
    extra = f" {args.baseline_rev} (s) | ratio |" if baseline else ""
    print(f"| backend | Gaussians | image | mean 3σ radius (px) | coverage | {what} (s) |{extra}")
    print("|---|---:|---:|---:|---:|---:|" + ("---:|---:|" if baseline else ""))
    for r in rows:
        tail = f" {r['baseline_seconds']:.4f} | {r['ratio']:.2f}x |" if "ratio" in r else (" | |" if baseline else "")
        print(f"| {r['backend']} | {r['n']:,} | {r['size']}² | {r['mean_radius_px']:.1f} | {r['coverage']:.2f} | "
              f"{r['seconds']:.4f} |{tail}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device_name(args.device), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
