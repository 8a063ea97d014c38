#!/usr/bin/env python
"""nerfstudio's stock splatfacto, trained on a CPU and exported by `ns-export gaussian-splat`: plain 3DGS
.ply maps made by another trainer's code (its initialisation, pose normalisation, densification and exporter),
for machines without a GPU. siren_ns's pure-torch rasterizer (gsplat's rules, tests/test_gpu_parity.py) stands
in for gsplat's CUDA kernels, splatfacto's one `.cuda()` call is made a no-op, and one default changes for the
small images a CPU can train on: no downscaled warm-up (--num-downscales). On a GPU, use ns-train splatfacto
itself (scripts/device_splatfacto_plys.sh).

    .venv/bin/python scripts/train_splatfacto_cpu.py DATA OUT [--steps 1000] [--downscale 8] [--num-downscales 0] [--seed-points]

Writes OUT/splatfacto/splatfacto/run/config.yml (the run) and OUT/splat.ply (the export). With --seed-points,
splatfacto starts from points triangulated from DATA's own photos and poses (siren_ns.method.triangulate),
as it would from COLMAP's: they go into a copy of DATA's transforms.json under OUT/data ("ply_file_path"),
the images linked, DATA untouched.
"""

from __future__ import annotations

import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("TORCHDYNAMO_DISABLE", "1")  # splatfacto torch.compiles get_viewmat; no compiler here

import torch  # noqa: E402
import tyro  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@dataclass
class Args:
    data: tyro.conf.Positional[Path]
    """A nerfstudio dataset (transforms.json and images)."""
    out: tyro.conf.Positional[Path]
    """Output folder: run/ and splat.ply."""
    steps: int = 1000
    """Training iterations (splatfacto's densification starts at 500)."""
    downscale: int = 8
    """nerfstudio-data --downscale-factor (images_8 at 8)."""
    seed: int = 42
    """machine.seed."""
    num_downscales: int = 0
    """splatfacto's --pipeline.model.num-downscales: train at 1/2^n of the images' size for its first 3000·n
    steps. Its default, 2, is meant for full-size photos; at images_8 (135×240) it trains at 34×60 pixels,
    where its screen-size split (every Gaussian over 5 % of the image, i.e. 3 pixels, is split every 100
    steps) fills the map with Gaussians that render as noise at the images' own size (train-view PSNR
    16.3 dB at 1000 steps, against 27.8 dB at 0)."""
    seed_points: bool = False
    """Initialise from points triangulated from the photos (known poses) instead of splatfacto's random ones."""
    train_args: str = ""
    """More ns-train options, as one string (e.g. "--pipeline.model.use-absgrad False")."""


def with_seed_points(data: Path, out: Path) -> Path:
    """OUT/data: DATA's transforms.json plus "ply_file_path" to points triangulated from its photos; image
    folders linked. -> the new data folder"""
    import json

    import numpy as np

    from siren_ns.io.atomic import write_text_atomic
    from siren_ns.io.nerfstudio_dataset import frame_pinhole, write_point_cloud_ply
    from siren_ns.method.triangulate import TriangulationConfig, load_views, triangulate_views

    meta = json.loads((data / "transforms.json").read_text(encoding="utf-8"))
    c2w, K, sizes = zip(*(frame_pinhole(f, meta) for f in meta["frames"]))
    dist = np.array([[meta.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")]] * len(c2w))
    views = load_views([data / f["file_path"] for f in meta["frames"]], torch.stack(K).numpy(), sizes,
                       torch.stack(c2w).numpy(), dist, TriangulationConfig().max_image_side)
    result = triangulate_views(views, TriangulationConfig())
    new = out / "data"
    new.mkdir(parents=True, exist_ok=True)
    for child in data.iterdir():
        if child.is_dir() and not (new / child.name).exists():
            (new / child.name).symlink_to(child.resolve())
    write_point_cloud_ply(new / "sparse_pc.ply", torch.from_numpy(result.points).float(),
                          torch.from_numpy(result.colors).float() / 255)
    write_text_atomic(new / "transforms.json", json.dumps({**meta, "ply_file_path": "sparse_pc.ply"}, indent=2))
    print(f"{len(result.points):,} seed points triangulated from {len(c2w)} photos")
    return new


def gsplat_on_cpu(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=0.01,
                  far_plane=1e10, sh_degree=None, render_mode="RGB", absgrad=False, rasterize_mode="classic",
                  backgrounds=None, **_unused):
    """gsplat.rasterization's signature and outputs (RGB or RGB+ED, alphas, info), computed by siren_ns.render."""
    from siren_ns.render import rasterize

    out = rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree=sh_degree,
                    backgrounds=backgrounds, absgrad=absgrad, antialiased=rasterize_mode == "antialiased",
                    near_plane=near_plane, far_plane=far_plane, backend="torch")
    if render_mode == "RGB":
        render = out.rgb
    elif render_mode == "RGB+ED":
        render = torch.cat((out.rgb, out.depth), -1)
    else:
        raise ValueError(f"render_mode {render_mode!r} is not supported on the CPU")
    return render, out.alpha, out.info


def main(args: Args) -> None:
    import nerfstudio.models.splatfacto as splatfacto
    from nerfstudio.scripts import exporter, train

    from siren_ns.method.model import _no_lpips_download

    if torch.cuda.is_available():
        raise SystemExit("CUDA is available: train with ns-train splatfacto itself")
    splatfacto.rasterization = gsplat_on_cpu
    torch.Tensor.cuda = lambda self, *a, **k: self  # splatfacto moves its intrinsics with .cuda()
    data = with_seed_points(args.data, args.out) if args.seed_points else args.data
    sys.argv = ["ns-train", "splatfacto", "--data", str(data), "--output-dir", str(args.out),
                "--experiment-name", "splatfacto", "--timestamp", "run", "--max-num-iterations", str(args.steps),
                "--machine.device-type", "cpu", "--machine.seed", str(args.seed), "--vis", "tensorboard",
                "--steps-per-save", str(args.steps), "--steps-per-eval-image", "0", "--steps-per-eval-batch", "0",
                "--steps-per-eval-all-images", "0",  # no eval: it needs LPIPS
                "--pipeline.model.num-downscales", str(args.num_downscales), *shlex.split(args.train_args),
                "nerfstudio-data", "--downscale-factor", str(args.downscale)]
    config = args.out / "splatfacto" / "splatfacto" / "run" / "config.yml"
    with _no_lpips_download():  # building the model (training, export) would fetch LPIPS's weights
        train.entrypoint()
        sys.argv = ["ns-export", "gaussian-splat", "--load-config", str(config), "--output-dir", str(args.out)]
        exporter.entrypoint()
    print(f"wrote {config} and {args.out / 'splat.ply'}")


if __name__ == "__main__":
    main(tyro.cli(Args))
