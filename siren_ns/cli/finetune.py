"""ns-siren-finetune: clean and improve a fused map by training it further on views rendered from its submaps.

    ns-siren-finetune --load-config fused/fused/semantic-splatfacto/<timestamp>/config.yml
    ns-siren-finetune --load-config RUN/config.yml --iterations 3000 --views.random 48 --submaps 1

For each submap of the fused run (as ns-siren-register recorded them in the run's siren_fused.json): plan views
around it in its own frame, render RGB, alpha and depth from it alone, carry the poses into the fused frame
with the registration's Sim(3), and write all views as one nerfstudio dataset whose masks let each view
supervise only where its submap draws. Then continue the fused run's training on it with nerfstudio's Trainer
(semantic-splatfacto, baked features carried through densification), into a new run:
OUTPUT_DIR/EXPERIMENT/semantic-splatfacto/<timestamp>/ (config.yml, nerfstudio_models/, dataset/,
siren_fused.json), which ns-viewer, ns-export and ns-siren-finetune itself open.
"""

from __future__ import annotations

import datetime
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import torch
import tyro
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from siren_ns.finetune.dataset import SubmapViews, write_finetune_dataset
from siren_ns.finetune.prune import dataset_views, prune_checkpoint, view_support
from siren_ns.finetune.views import ViewPlanConfig, plan_submap_views
from siren_ns.io import MapReadError, read_map
from siren_ns.io.atomic import folder_problem
from siren_ns.io.fused_record import FusedRecord, read_fused_record, write_fused_record
from siren_ns.io.nerfstudio_run import newest_checkpoint, read_run_config
from siren_ns.io.training_cameras import map_training_cameras
from siren_ns.method.run_format import METHOD_NAME
from siren_ns.render.visibility import DepthBuffers, depth_buffers

PRUNED_START = "pruned-start.ckpt"
"""With --prune: the pruned copy of the fused checkpoint that training starts from, in the new run's folder."""


class FinetuneError(SystemExit):
    """A clear, one-line failure found before training: exit status 1, no input touched, no run written."""

    def __init__(self, message: str):
        super().__init__(f"ns-siren-finetune: {message}")


@dataclass
class FinetuneConfig:
    """Continue training a fused map (a run written by ns-siren-register) on views rendered from its submaps."""

    load_config: Path
    """The fused run's config.yml (or its folder): ns-siren-register's run, or a run this command wrote."""
    output_dir: Optional[Path] = None
    """Receives the new run, at OUTPUT_DIR/EXPERIMENT/semantic-splatfacto/<timestamp>/.
    Default: the output folder the fused run is in (its experiment folder's parent)."""
    experiment: Optional[str] = None
    """Experiment name of the new run; default: the fused run's, with '-finetuned' appended (once)."""
    iterations: int = 2000
    """Training iterations, counted from the fused run's last checkpoint."""
    submaps: tuple[int, ...] = ()
    """Submaps that give views, by index: 0 is the reference, then the others in registration order.
    Default: all."""
    views: ViewPlanConfig = field(default_factory=ViewPlanConfig)
    """Views rendered from each submap (at its training cameras, or orbits, inside and random views; resolution;
    field of view)."""
    mask_min_alpha: float = 0.5
    """A pixel supervises the fused map only where its submap's accumulated opacity reaches this."""
    coverage_masks: bool = False
    """Also mask each view to the part of its submap that the submap's own training cameras saw, in at least as
    many views as any other submap's (depth-tested; for submaps that are nerfstudio runs whose dataset is still
    where their config.yml says; .ply submaps: opacity only). Off by default since the views sit at the
    submaps' training cameras: there each submap's render is what its photos showed, and the masks kept the
    source's views from correcting where the fusion kept the target's Gaussians (real fox pair, 150 CPU
    iterations: 24 % of the gap to an all-photos run closed with them, 53 % without)."""
    coverage_tolerance: float = 0.1
    """How far behind a submap's surface, as a fraction of the depth, a point still counts as seen by its
    cameras (as the fusion's --fusion.coverage-tolerance)."""
    min_coverage: float = 0.01
    """Views whose mask covers less than this fraction of the image are left out."""
    seed: int = 0
    """Seed of the random views and of training."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where rendering and training run; auto: CUDA when available."""
    vis: Literal["tensorboard", "viewer", "viewer+tensorboard", "wandb", "viewer+wandb", "comet",
                 "viewer+comet"] = "tensorboard"
    """nerfstudio's visualiser during training (viewer: ns-viewer's web viewer while training)."""
    steps_per_save: int = 2000
    """Write a checkpoint every this many steps (and always at the end)."""
    densify: bool = False
    """splatfacto's refinement while finetuning (split, clone, cull, opacity resets, on its schedule counted from
    the fused run's step), without its screen-size rules, which belong to a new map's first steps. Off: the
    fused map's Gaussians are optimised as they are. Measured on a real fox pair (CPU, 600 iterations): with
    it, held-out PSNR falls from 23.2 dB to 18.8 dB at the first refinement (17.8 dB with the screen-size
    rules)."""
    prune: bool = False
    """Before training, remove the fused map's Gaussians that no view supervises: those whose blending weights,
    summed over the masked-in pixels of every rendered view, stay under --prune-min-weight. Finetuning gives
    them no gradient, so they would stay as they are (floaters outside every submap's views among them)."""
    prune_min_weight: float = 0.5
    """Pruning threshold, in pixels' worth of blending weight over all views."""
    save_only_latest_checkpoint: bool = True
    """Keep only the newest checkpoint (nerfstudio's default); off: keep one every --steps-per-save."""


@dataclass
class FinetuneResult:
    config: Path
    """The new run's config.yml."""
    dataset: Path
    """The rendered dataset's transforms.json."""
    views: dict
    """Submap index -> views in the dataset."""
    dropped: dict
    """Submap index -> views left out (too little of the submap in them)."""
    step: int
    """Step of the new run's last checkpoint."""
    seconds: dict
    """Wall-clock seconds of rendering and of training."""


def _fused_run(path: Path) -> tuple[Path, dict, FusedRecord, Path, int]:
    """-> (config.yml, its plain data, the record, newest checkpoint, its step); FinetuneError otherwise."""
    config = path / "config.yml" if path.is_dir() else path
    try:
        plain = read_run_config(config)
        if plain["method_name"] != METHOD_NAME:
            raise MapReadError(config, f"a {plain['method_name']} run, not a fused run of ns-siren-register "
                                       f"({METHOD_NAME})")
        record = read_fused_record(config)
        ckpt, step = newest_checkpoint(config, plain)
    except MapReadError as e:
        raise FinetuneError(str(e)) from None
    return config, plain, record, ckpt, step


def _check_options(cfg: FinetuneConfig, record: FusedRecord) -> list[int]:
    if cfg.iterations < 1:
        raise FinetuneError(f"--iterations must be at least 1, got {cfg.iterations}")
    if cfg.views.per_submap() < 1:
        raise FinetuneError("no views to render: --views.orbit, --views.inside and --views.random are all 0")
    if cfg.views.width < 8 or cfg.views.height < 8:
        raise FinetuneError(f"--views.width/--views.height must be at least 8 pixels, got "
                            f"{cfg.views.width}x{cfg.views.height}")
    if cfg.prune and not cfg.prune_min_weight > 0:
        raise FinetuneError(f"--prune-min-weight must be positive, got {cfg.prune_min_weight}")
    if not 0 < cfg.mask_min_alpha <= 1:
        raise FinetuneError(f"--mask-min-alpha must be in (0, 1], got {cfg.mask_min_alpha}")
    n = len(record.submaps)
    chosen = list(dict.fromkeys(cfg.submaps)) or list(range(n))
    bad = [k for k in chosen if not 0 <= k < n]
    if bad:
        raise FinetuneError(f"--submaps {' '.join(map(str, bad))}: the fused run has {n} submaps (0 to {n - 1})")
    return chosen


def _device(cfg: FinetuneConfig) -> str:
    if cfg.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise FinetuneError("--device cuda, but CUDA is not available here (use --device cpu)")
    return cfg.device


def _read_submaps(config: Path, record: FusedRecord, chosen: list[int], console: Console) -> dict:
    maps = {}
    for k in chosen:
        sub = record.submaps[k]
        if not sub.path.exists():
            given = f", given to the registration as {sub.given_as}" if sub.given_as else ""
            raise FinetuneError(f"{sub.path}: submap {k} of {config} is missing (moved or deleted since the "
                                f"registration{given})")
        try:
            with console.status(f"reading submap {k}: {sub.path}"):
                gmap = read_map(sub.path, drop_invalid=record.drop_invalid)
        except MapReadError as e:
            raise FinetuneError(f"{e} (submap {k} of {config})") from None
        if sub.gaussians is not None and len(gmap) != sub.gaussians:
            raise FinetuneError(f"{sub.path}: has {len(gmap):,} Gaussians, but the registration read "
                                f"{sub.gaussians:,}: submap {k} changed since {config} was fused")
        console.print(f"read submap {k}: {sub.path} ({len(gmap):,} Gaussians, scale into the fused frame "
                      f"{sub.T_fused_submap.s:.4g})")
        maps[k] = gmap
    return maps


def _training_cameras(k: int, path: Path, cfg: FinetuneConfig, console: Console):
    """Submap k's training cameras (`map_training_cameras`), or None, saying what they are used for."""
    cams, why = map_training_cameras(path)
    if cams is None:
        console.print(f"{'[yellow]' if 'unreadable' in why else ''}submap {k}: no training cameras ({path}: {why}): "
                      "its views are planned around it" + (" and masked by its opacity alone" if cfg.coverage_masks
                                                           else ""))
        return None
    uses = (["views at and near them"] if cfg.views.at_training_cameras else []) + (
        ["masks of what they saw best"] if cfg.coverage_masks else [])
    console.print(f"submap {k}: {len(cams.c2w)} training cameras" + (f" ({' and '.join(uses)})" if uses else ""))
    return cams


def _coverage(gmap, cams, device) -> Optional[DepthBuffers]:
    """A submap's depth at its training cameras, or None without cameras (alpha masks only)."""
    return None if cams is None else depth_buffers(gmap, cams.c2w, cams.K, cams.size, device=device)


def _new_run_dir(output_dir: Path, experiment: str) -> tuple[Path, str]:
    base = datetime.datetime.now().strftime("%Y-%m-%d_%H%M%S")
    timestamp, k = base, 1
    while (output_dir / experiment / METHOD_NAME / timestamp).exists():
        k += 1
        timestamp = f"{base}-{k}"
    return output_dir / experiment / METHOD_NAME / timestamp, timestamp


def _remove_empty(folders: list[Path]) -> None:
    """Remove the folders this run created, innermost first, where they are still empty."""
    for d in folders:
        try:
            d.rmdir()
        except OSError:
            return


def _has_checkpoint(run_dir: Path) -> bool:
    return any((run_dir / "nerfstudio_models").glob("step-*.ckpt"))


def run(cfg: FinetuneConfig, console: Optional[Console] = None) -> FinetuneResult:
    """Renders the submaps' views and continues the fused run's training on them. Raises FinetuneError (a
    SystemExit) for bad input, before anything is written."""
    console = console or Console()
    config, _, record, ckpt, step = _fused_run(Path(cfg.load_config))
    chosen = _check_options(cfg, record)
    device = _device(cfg)
    from siren_ns.method.finetune import finetune_config, load_trainer_config, train  # nerfstudio: slow import

    try:
        base = load_trainer_config(config)
    except ValueError as e:
        raise FinetuneError(f"{config}: {e}") from None
    maps = _read_submaps(config, record, chosen, console)
    training = {k: _training_cameras(k, record.submaps[k].path, cfg, console) for k in chosen}
    submaps = [SubmapViews(k, maps[k], record.submaps[k].T_fused_submap,
                           plan_submap_views(maps[k], cfg.views, cfg.seed + k, training[k]),
                           _coverage(maps[k], training[k], device) if cfg.coverage_masks else None)
               for k in chosen]

    output_dir = (cfg.output_dir or config.resolve().parent.parent.parent.parent).resolve()
    problem = folder_problem(output_dir)
    if problem:
        raise FinetuneError(f"--output-dir {output_dir} {problem}")
    experiment = cfg.experiment or (base.experiment_name if str(base.experiment_name).endswith("-finetuned")
                                    else f"{base.experiment_name}-finetuned")
    run_dir, timestamp = _new_run_dir(output_dir, experiment)
    staging = run_dir.with_name(f".{timestamp}.tmp-{os.getpid()}")
    made = [d for d in (run_dir.parent, run_dir.parent.parent, output_dir) if not d.exists()]  # innermost first
    t0 = time.perf_counter()
    try:
        total = sum(len(s.cameras) for s in submaps)
        columns = (TextColumn("rendering views of {task.fields[n]} submap(s)"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn())
        with Progress(*columns, console=console) as progress:
            task = progress.add_task("render", total=total, n=len(submaps))
            summary = write_finetune_dataset(submaps, staging / "dataset", cfg.mask_min_alpha, cfg.min_coverage,
                                             cfg.coverage_tolerance, device,
                                             lambda done, _: progress.update(task, completed=done))
        if summary.n_views == 0:
            raise FinetuneError(f"{config}: no view is usable: in each of the {total} views rendered from submaps "
                                f"{', '.join(map(str, chosen))}, less than {cfg.min_coverage:.1%} of the pixels reach "
                                f"alpha {cfg.mask_min_alpha} (--min-coverage, --mask-min-alpha, --views.*)")
        for k in chosen:
            line = f"submap {k}: {summary.written[k]} views"
            if summary.dropped[k]:
                line += f" ({summary.dropped[k]} left out: too little of the submap in them)"
            console.print(line if summary.written[k] else f"[yellow]{line}: this submap supervises nothing")
        pruned = 0
        if cfg.prune:
            with console.status("measuring which Gaussians the views supervise"):
                support = view_support(read_map(config), dataset_views(summary.transforms), device)
            keep = support >= cfg.prune_min_weight
            if not keep.any():
                raise FinetuneError(f"{config}: --prune would remove every Gaussian: none gets "
                                    f"{cfg.prune_min_weight} pixels of blending weight in the rendered views")
            pruned = prune_checkpoint(ckpt, keep, staging / PRUNED_START)
            console.print(f"pruned {pruned:,} of {len(support):,} Gaussians that no view supervises "
                          f"(under {cfg.prune_min_weight} pixels of blending weight)")
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, run_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        _remove_empty(made)
        raise
    t_render = time.perf_counter() - t0

    t0 = time.perf_counter()
    try:
        history = record.history + [{
            "finetuned_from": str(config.resolve()), "checkpoint": str(ckpt), "step": step,
            "iterations": cfg.iterations, "submaps": chosen, "views": summary.written, "dropped": summary.dropped,
            "mask_min_alpha": cfg.mask_min_alpha, "seed": cfg.seed, "pruned": pruned,
        }]
        write_fused_record(FusedRecord(record.submaps, record.reference, record.drop_invalid, record.transform_json,
                                       history), run_dir)
        start = run_dir / PRUNED_START if cfg.prune else ckpt
        tcfg = finetune_config(base, data=run_dir / "dataset", checkpoint=start,
                               output_dir=output_dir, experiment=experiment, timestamp=timestamp,
                               iterations=cfg.iterations, device=device, vis=cfg.vis, seed=cfg.seed,
                               steps_per_save=cfg.steps_per_save,
                               save_only_latest_checkpoint=cfg.save_only_latest_checkpoint,
                               densify=cfg.densify, start_step=step)
        console.print(f"training {config.parent.name} further for {cfg.iterations} iterations on "
                      f"{summary.n_views} views (from step {step}, on {device})")
        trainer = train(tcfg)
    except BaseException:
        if not _has_checkpoint(run_dir):  # nothing worth keeping (or resuming)
            shutil.rmtree(run_dir, ignore_errors=True)
            _remove_empty(made)
        raise
    t_train = time.perf_counter() - t0
    new_config = run_dir / "config.yml"
    console.print(f"wrote the finetuned run {new_config} (step {trainer.step})\n  ns-viewer --load-config {new_config}")
    return FinetuneResult(new_config, run_dir / "dataset" / summary.transforms.name, summary.written,
                          summary.dropped, trainer.step, {"render": t_render, "train": t_train})


def entrypoint() -> None:
    run(tyro.cli(FinetuneConfig))


if __name__ == "__main__":
    entrypoint()
