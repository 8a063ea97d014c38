#!/usr/bin/env python
"""The fused fox map at real photos no run trained on: register a fox pair, finetune the fusion, and measure
PSNR/SSIM at the held-out photos of (a) the reference run (all photos but the held-out ones), (b) the fused
map, (c) the fused map after finetuning, at each checkpoint; the fraction of the (a)−(b) gap closed.

    .venv/bin/python scripts/make_fox_pairs.py --out bench_out/fox_pairs --name heldout --holdout-every 10 \\
        --reference-run
    .venv/bin/python scripts/bench_fox_fusion.py bench_out/fox_pairs/heldout --iterations 600 --save-every 150

Writes PAIR/fusion_eval/{LABEL_eval.json, LABEL_renders.png, renders/<stage>/<photo>.png}; prints a table. The pair must be
built with --holdout-every and --reference-run.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from siren_ns.bench.fox_pairs import image_folder, read_pair, register  # noqa: E402
from siren_ns.bench.floaters import count_floaters, supported_cells  # noqa: E402
from siren_ns.bench.heldout import map_quality, read_heldout_photos  # noqa: E402
from siren_ns.io.atomic import write_bytes_atomic, write_text_atomic  # noqa: E402


@dataclass
class BenchFoxFusion:
    pair: tyro.conf.Positional[Path]
    """A fox pair built with --holdout-every and --reference-run (its folder or pair.json)."""
    iterations: int = 600
    """Finetuning iterations."""
    save_every: int = 150
    """Checkpoint (and measure) every this many finetuning iterations."""
    device: str = "cpu"
    """Registration, finetuning and rendering device."""
    views: int = 24
    """Finetuning views per submap (at and near its training cameras; with --no-at-training-cameras, half orbit,
    half random)."""
    at_training_cameras: bool = True
    """Finetuning views at and near each submap's training cameras (`ViewPlanConfig.at_training_cameras`)."""
    view_size: tuple[int, int] = (320, 240)
    """Finetuning views' width and height."""
    prune: bool = False
    """Finetune with --prune (Gaussians no view supervises removed first)."""
    densify: bool = False
    """Finetune with --densify (splatfacto's refinement on)."""
    label: str = "finetune"
    """Sub-folder of OUT for this finetuning (compare settings on one registration with --reuse-registration)."""
    register_args: str = "--force"
    """Extra ns-siren-register options, as one string (split like a shell line)."""
    coverage_masks: bool = False
    """ns-siren-finetune's --coverage-masks (each pixel of a submap's view supervises only where that submap's
    cameras saw the place at least as often as the other's)."""
    reuse_registration: bool = False
    """Keep PAIR/fusion_eval/registration when it holds a fused run."""
    floater_voxel: float = 0.01
    """Voxel of the floater count, as a fraction of the fused map's robust box diagonal."""
    support_opacity: float = 0.5
    """A submap's Gaussians this opaque are its confident content; a fused Gaussian (at least 0.05 opaque)
    farther than one voxel from every submap's confident content counts as a floater."""
    out: Optional[Path] = None
    """Output folder; default PAIR/fusion_eval."""
    photos_folder: Optional[str] = None
    """Capture folder of the held-out photos; default the one the runs trained on."""


def fused_config(reg_dir: Path) -> Path:
    found = sorted(reg_dir.glob("fused/**/config.yml"))
    if not found:
        raise SystemExit(f"{reg_dir}: no fused run (config.yml) written by ns-siren-register")
    return found[-1]


def model_frame(gmap):
    from siren_ns.geometry.sim3 import Sim3
    from siren_ns.geometry.frames import model_from_data

    dp = gmap.extra.get("dataparser_transforms")
    return model_from_data(dp) if dp else Sim3.identity()


def montage(renders: Path, stages: list[str], names: list[str], path: Path) -> None:
    """One PNG: a row per stage (its label on the left), a column per photo."""
    import cv2
    import numpy as np

    rows = []
    for stage in stages:
        tiles = [cv2.imread(str(renders / stage / Path(n).with_suffix(".png").name)) for n in names]
        row = np.concatenate(tiles, axis=1)
        label = np.zeros((row.shape[0], 150, 3), np.uint8)
        cv2.putText(label, stage.replace("_", " "), (4, row.shape[0] // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate((label, row), axis=1))
    ok, buf = cv2.imencode(".png", np.concatenate(rows, axis=0))
    if ok:
        write_bytes_atomic(path, buf.tobytes())


def main(args: BenchFoxFusion) -> None:
    from siren_ns.cli.finetune import FinetuneConfig
    from siren_ns.cli.finetune import run as finetune
    from siren_ns.finetune.views import ViewPlanConfig
    from siren_ns.io import read_map
    from siren_ns.io.fused_record import read_fused_record
    from siren_ns.io.nerfstudio_run import read_nerfstudio_run, read_run_config, run_checkpoints

    pair = read_pair(args.pair)
    info = pair.info
    if not info.get("heldout_frames") or not info.get("reference"):
        raise SystemExit(f"{pair.root}: built without held-out photos or reference run "
                         "(make_fox_pairs.py --holdout-every K --reference-run)")
    out = Path(args.out or pair.root / "fusion_eval")
    settings = info["settings"]
    folder = args.photos_folder or image_folder(int(settings["downscale"]))
    photos = read_heldout_photos(Path(settings["capture"]), info["heldout_frames"], folder)
    from siren_ns.images import save_png

    for name, img in zip(photos.names, photos.images):
        save_png(out / "renders" / "photo" / Path(name).with_suffix(".png").name, img)
    print(f"{len(photos.names)} held-out photos, {photos.cameras.width}x{photos.cameras.height}, from {folder}")

    supports, voxel = None, None  # the submaps' confident content, once the fusion exists

    def quality(gmap, stage: str, frame_of=None) -> dict:
        q = map_quality(gmap, photos, model_frame(frame_of or gmap), args.device, save_dir=out / "renders" / stage)
        q["gaussians"] = len(gmap)
        if supports is not None:
            q["floaters"] = count_floaters(gmap, supports, voxel)
        print(f"  {stage:<24} PSNR {q['psnr']:6.2f} ± {q['psnr_std']:.2f}  SSIM {q['ssim']:.3f}  "
              f"({len(gmap):,} Gaussians" + (f", {q['floaters']:,} floaters)" if "floaters" in q else ")"))
        return q

    results = {"pair": str(pair.root), "device": args.device, "heldout_frames": photos.names,
               "size": [photos.cameras.width, photos.cameras.height]}
    results["reference"] = quality(read_map(info["reference"]["config"]), "reference")
    results["target_only"] = quality(read_map(pair.target_config), "target_only")

    reg_dir = out / "registration"
    if not (args.reuse_registration and list(reg_dir.glob("fused/**/config.yml"))):
        reg = register(pair, reg_dir, source="run", extra_args=("--device", args.device, *shlex.split(args.register_args)))
        if reg.get("returncode") != 0:
            raise SystemExit(f"ns-siren-register failed:\n{reg.get('log')}")
        results["registration"] = {k: reg.get(k) for k in ("RE_deg", "TE_pct", "SE_pct", "trusted", "route",
                                                           "wall_seconds")}
        print(f"  registration: RE {reg['RE_deg']:.3f}°, TE {reg['TE_pct']:.3f} %, SE {reg['SE_pct']:.3f} %, "
              f"trusted {reg['trusted']}, {reg['wall_seconds']} s")
    fused = fused_config(reg_dir)
    fused_map = read_map(fused)
    start_step = int(fused_map.extra["step"])
    lo, hi = fused_map.robust_box()
    voxel = args.floater_voxel * (hi - lo).norm().item()
    supports, moved = [], []
    for sub in read_fused_record(fused).submaps:
        moved.append(read_map(sub.path).transformed(sub.T_fused_submap))
        supports.append(supported_cells(moved[-1].means[moved[-1].opacities >= args.support_opacity], voxel))
    # the source alone, moved by the registration: what the fusion could take from it at these photos
    results["source_only"] = quality(moved[-1], "source_only", frame_of=fused_map)
    results["fused"] = quality(fused_map, "fused")

    half = args.views // 2
    t0 = time.perf_counter()
    ft = finetune(FinetuneConfig(load_config=fused, output_dir=out / args.label, iterations=args.iterations,
                                 steps_per_save=args.save_every, save_only_latest_checkpoint=False, prune=args.prune,
                                 densify=args.densify, coverage_masks=args.coverage_masks,
                                 device=args.device,
                                 views=ViewPlanConfig(orbit=half, random=args.views - half,
                                                      width=args.view_size[0], height=args.view_size[1],
                                                      at_training_cameras=args.at_training_cameras)))
    results["finetune_seconds"] = {**ft.seconds, "wall": time.perf_counter() - t0}
    ckpts = run_checkpoints(ft.config, read_run_config(ft.config))
    train_s, end = ft.seconds["train"], ckpts[-1][1].stat().st_mtime
    rows = []
    a, b = results["reference"]["psnr"], results["fused"]["psnr"]
    for step, path in ckpts:
        q = quality(read_nerfstudio_run(ft.config, step=step), f"{args.label}_{step - start_step}")
        # a checkpoint's training time: the run's training seconds less the time its later checkpoints took
        seconds = max(0.0, train_s - (end - path.stat().st_mtime))
        # the gap closed means something only where the fusion is worse than the reference
        q.update(iterations=step - start_step, train_seconds=seconds,
                 gap_closed=(q["psnr"] - b) / (a - b) if a - b > 0.1 else None)
        rows.append(q)
    results["finetuned"] = rows
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / f"{args.label}_eval.json", json.dumps(results, indent=2) + "\n")
    print(f"\n| map | PSNR (dB) | SSIM | Gaussians | floaters | gap closed |\n|---|---|---|---|---|---|")
    for name in ("reference", "target_only", "source_only", "fused"):
        r = results[name]
        fl = f"{r['floaters']:,}" if "floaters" in r else ""
        print(f"| {name} | {r['psnr']:.2f} ± {r['psnr_std']:.2f} | {r['ssim']:.3f} | {r['gaussians']:,} | {fl} | |")
    for r in rows:
        t = f", {r['train_seconds']:.0f} s"
        g = "(fused ≥ reference)" if r["gap_closed"] is None else f"{100 * r['gap_closed']:.0f} %"
        print(f"| finetuned {r['iterations']} it{t} | {r['psnr']:.2f} ± {r['psnr_std']:.2f} | {r['ssim']:.3f} | "
              f"{r['gaussians']:,} | {r['floaters']:,} | {g} |")
    stages = ["photo", "reference", "target_only", "fused"] + [f"{args.label}_{r['iterations']}" for r in rows]
    # the three photos that finetuning changed most, in capture order
    change = {f["name"]: abs(l["psnr"] - f["psnr"]) for f, l in zip(results["fused"]["per_image"],
                                                                    (rows[-1] if rows else results["fused"])["per_image"])}
    shown = sorted(sorted(photos.names, key=lambda n: -change.get(n, 0.0))[:3], key=photos.names.index)
    montage(out / "renders", stages, shown, out / f"{args.label}_renders.png")
    print(f"wrote {out / f'{args.label}_eval.json'} and {out / f'{args.label}_renders.png'}")


if __name__ == "__main__":
    main(tyro.cli(BenchFoxFusion))
