"""ns-siren-register: register two or more Gaussian-splat maps with no initial guess and fuse them.

    ns-siren-register --source A/config.yml --target B/config.yml --output-dir fused/
    ns-siren-register --maps ref.ply b.ply c.ply --output-dir fused/     # each registered to the first
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, Optional

import torch
import tyro
from rich.console import Console

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.io import MapReadError, read_map, write_ply
from siren_ns.io.atomic import folder_problem, write_json_atomic, write_text_atomic
from siren_ns.io.fused_record import FusedRecord, Submap, write_fused_record
from siren_ns.io.training_cameras import map_training_cameras
from siren_ns.method.run_format import write_nerfstudio_run
from siren_ns.registration.contest import describe
from siren_ns.registration.content import ContentConfig, content_mask, with_features_of
from siren_ns.geometry.frames import in_data_frames
from siren_ns.registration.fuse import FuseConfig, best_seen, fuse
from siren_ns.registration.fine import FineConfig
from siren_ns.registration.lift import LiftConfig, lift_features
from siren_ns.registration.pipeline import CoarseConfig, RegistrationError, register_pair, unusable_reason
from siren_ns.registration.report import overlap_pictures, report_markdown
from siren_ns.render.visibility import depth_buffers
from siren_ns.semantics.encoders import package_version


class RegisterError(SystemExit):
    """A clear, one-line failure: exit status 1, nothing written to the output folder."""

    def __init__(self, message: str):
        super().__init__(f"ns-siren-register: {message}")


@dataclass
class RegisterConfig:
    """Register Gaussian-splat maps (nerfstudio runs, 3DGS .ply, compressed .ply or .splat files) and fuse them
    into one."""

    source: Optional[Path] = None
    """Map to move: a nerfstudio run's config.yml (or its folder), a 3DGS .ply (INRIA or PlayCanvas compressed) or
    a .splat."""
    target: Optional[Path] = None
    """Map whose frame the result is in."""
    maps: tuple[Path, ...] = ()
    """Instead of --source/--target: two or more maps, each registered to the first."""
    output_dir: Path = Path("outputs/siren-fused")
    """Receives transform.json, report.md with pictures, fused.ply and the fused map as a nerfstudio run."""
    method: Literal["r", "nr"] = "r"
    """SIREN-R (closed form inside RANSAC) or SIREN-NR (closed form alone)."""
    queries: tuple[str, ...] = ()
    """Text queries selecting the Gaussians to match (needs a CLIP-like encoder); default: automatic selection."""
    fine: bool = True
    """Fine photometric stage after the coarse one: both maps rendered around their overlap, optical flow (or
    SIFT) between the renders, the residual Sim(3), then ICP; the result must be confirmed by the renders to be
    trusted (--no-fine: coarse only, without that confirmation; on the generated suites coarse only trusts a
    hard-plain result 1.0° off, which the fine stage takes to 0.59°; on a real pair coarse-only SIREN-NR trusted
    a result 1.4° off, which the fine stage takes to 0.10°)."""
    gt_transform: Optional[Path] = None
    """A ground-truth T_target_source (a transform.json of ours, or a JSON 4x4 matrix or {"matrix": 4x4}), in the
    maps' model frames, or in their data frames under "T_target_source_data_frames": the errors of each stage
    go into transform.json and report.md."""
    seed: int = 0
    """Seed of every random choice."""
    device: str = "cpu"
    """Device (cpu, cuda) for rendering and encoding views (lifting features, the depth checks, the fine stage),
    the coarse stage (feature similarity, RANSAC's scoring, the ICP polish, the support check) and the
    fusion's dedupe radius. FPFH (open3d) stays on the CPU."""
    force: bool = False
    """Fuse and write even when the result is not trusted (support or depth agreement below the thresholds)."""
    drop_invalid: bool = False
    """Drop Gaussians with NaN/inf parameters from the inputs instead of refusing them."""
    experiment: str = "fused"
    """Experiment name of the fused nerfstudio run."""
    dataset_views: int = 24
    """Views rendered from the fused map into its run's dataset (for ns-viewer and further training)."""
    view_width: int = 320
    """Width of the report's pictures and of the dataset's views, pixels."""
    view_height: int = 240
    """Height of the report's pictures and of the dataset's views, pixels."""
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    """Coarse-stage settings (--method, --queries, --seed and --device above override theirs)."""
    fine_stage: FineConfig = field(default_factory=FineConfig)
    """Fine-stage settings (views, correspondences, solver, rounds, the confirmation threshold; --device above
    overrides its device)."""
    lift: LiftConfig = field(default_factory=LiftConfig)
    """How features are made for maps that have none."""
    content: ContentConfig = field(default_factory=ContentConfig)
    """Which Gaussians are registered: a map in a sparse shell of background Gaussians (random initialisation) is
    registered by its content box alone; fusion keeps every Gaussian."""
    fusion: FuseConfig = field(default_factory=FuseConfig)
    """How the registered maps are merged."""


def _input_paths(cfg: RegisterConfig) -> list[Path]:
    if cfg.maps and (cfg.source or cfg.target):
        raise RegisterError("give either --maps or --source/--target, not both")
    if cfg.maps:
        if len(cfg.maps) < 2:
            raise RegisterError("--maps needs at least two maps")
        return list(cfg.maps)
    if cfg.source is None or cfg.target is None:
        raise RegisterError("give --source and --target (or --maps A B ...)")
    return [cfg.target, cfg.source]


OUTPUT_FILES = ("transform.json", "report.md", "fused.ply")
"""What a registration writes at the top of --output-dir (besides pictures and the run folder)."""


def _check_output_dir(out: Path, inputs: list[Path]) -> None:
    """Refuse, before any work, an output folder that cannot be made or whose outputs would replace an input."""
    problem = folder_problem(out)
    if problem:
        raise RegisterError(f"--output-dir {out} {problem}")
    written = {(out / name).resolve() for name in OUTPUT_FILES}
    for p in inputs:
        if p.resolve() in written:
            raise RegisterError(f"{p}: the registration would write its {p.name} over this input; choose another "
                                f"--output-dir")


def _with_features(maps: list[GaussianMap], cfg: RegisterConfig, console: Console,
                   cameras: Optional[list] = None) -> list[GaussianMap]:
    """Every map with features of one encoder: lift them where missing or of another encoder, from views at its
    training cameras where `cameras` (`map_training_cameras` of each map) has them (`lift_views`)."""
    from siren_ns.semantics import EncoderWeightsMissing, available_encoders

    have = {(m.encoder, m.features.shape[1]) for m in maps if m.features is not None}
    if len(have) == 1 and all(m.features is not None for m in maps):
        return maps
    existing = {e for e, _ in have}
    enc = cfg.lift.encoder
    if len(existing) == 1 and next(iter(existing)) in available_encoders():
        own = next(iter(existing))
        try:  # the maps' own encoder keeps their features' meaning (text queries), where it can run here
            from siren_ns.semantics import get_encoder

            get_encoder(own)
            enc = own
        except EncoderWeightsMissing as e:
            console.print(f"[yellow]the maps' encoder '{own}' cannot run here ({str(e).splitlines()[0]}): lifting "
                          f"with --lift.encoder '{enc}' instead")
    lift = replace(cfg.lift, encoder=enc)
    # Every map is lifted, those with trained features too: lifted and trained features of one encoder are not
    # alike enough to match (real fox pair: 11 % of pairs agree, refused; both lifted: 25 %, trusted).
    out = []
    for k, m in enumerate(maps):
        cams = cameras[k][0] if cameras else None
        why = ("has no features" if m.features is None else f"has '{m.encoder}' features" if m.encoder != enc
               else f"has {m.features.shape[1]}-wide features, unlike another map's" if len(have) > 1
               else "is lifted too, like the other maps")
        t = time.perf_counter()
        with console.status(f"{Path(m.source).name} {why}: lifting '{enc}' features from rendered views") as st:
            try:
                m = lift_features(m, lift, lambda i, n: st.update(f"lifting '{enc}' features: view {i}/{n}"),
                                  device=cfg.device, training=cams)
            except EncoderWeightsMissing as e:
                raise RegisterError(f"{m.source} {why} and encoder '{enc}' cannot run: {e}") from None
            except (KeyError, ValueError) as e:
                raise RegisterError(f"{m.source}: lifting features failed: {e}") from None
        console.print(f"lifted '{enc}' features onto {Path(m.source).name} (it {why}) in {time.perf_counter() - t:.1f} "
                      f"s ({m.extra['lifted']['views']} views, {m.extra['lifted']['views_from']}, "
                      f"{m.extra['lifted']['seen_fraction']:.0%} of Gaussians seen)")
        out.append(m)
    return out


def _read_ground_truth(path: Path) -> tuple[str, Sim3]:
    """-> ("model" or "data", T_target_source) from a transform.json of ours, a 4x4 matrix, or {"matrix": 4x4}."""
    try:
        doc = json.loads(path.read_text())
        frame = "model"
        if isinstance(doc, dict) and doc.get("pairs") and len(doc["pairs"]) == 1:
            doc = doc["pairs"][0]
        if isinstance(doc, dict) and doc.get("T_target_source_data_frames"):
            frame, doc = "data", doc["T_target_source_data_frames"]
        elif isinstance(doc, dict) and "T_target_source" in doc:
            doc = doc["T_target_source"]
        matrix = doc["matrix"] if isinstance(doc, dict) else doc
        return frame, Sim3.from_matrix(torch.tensor(matrix, dtype=torch.float64))
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as e:
        raise RegisterError(f"{path}: not a ground-truth transform (a 4x4 matrix, {{\"matrix\": ...}} or a "
                            f"transform.json with one pair): {e}") from None


def _stage_errors(ground_truth: tuple[str, Sim3], res, source: GaussianMap, target: GaussianMap) -> dict:
    """RE/TE/SE of the coarse and the final transform against the ground truth (in the model frames, where a
    data-frame truth is moved by both runs' dataparser transforms; the errors are the same in either)."""
    from siren_ns.geometry.metrics import registration_errors
    from siren_ns.geometry.frames import in_model_frames

    frame, T_true = ground_truth
    if frame == "data":
        T_true = in_model_frames(T_true, source.extra, target.extra)
        if T_true is None:
            return {"error": "the ground truth is in data frames, but a map is not a run with a dataparser transform"}
    stages = {"coarse": Sim3.from_dict(res.fine["T_target_source_coarse"])} if res.fine else {}
    stages["final"] = res.T_target_source
    pts, ext = source.means.double(), target.robust_extent()
    return {name: registration_errors(T, T_true, pts, ext) for name, T in stages.items()}


def _relevancy_fn(encoder_name: str, queries: tuple[str, ...]):
    from siren_ns.semantics import (EncoderWeightsMissing, available_encoders, encoder_has_text, get_encoder,
                                    text_relevancy)

    if encoder_name not in available_encoders() or not encoder_has_text(encoder_name):
        raise RegisterError(f"--queries need an encoder with a text tower; these maps' features come from "
                            f"'{encoder_name}', which has none (leave --queries out for automatic selection)")
    try:
        enc = get_encoder(encoder_name)
    except EncoderWeightsMissing as e:
        raise RegisterError(str(e)) from None
    return lambda feats, qs: torch.stack([text_relevancy(enc, feats, q) for q in qs]).amax(0)


def _best_seen(paths: list[Path], maps: list, results: list, cfg: RegisterConfig, console: Console,
               training: list):
    """The fusion's coverage rule (FuseConfig.coverage): each map without the Gaussians whose place another
    map's training cameras (`training`: `map_training_cameras` of each map) saw in more views.
    -> (maps, what was done, for transform.json)"""
    if not cfg.fusion.coverage:
        return maps, {"applied": False, "why": "--fusion.no-coverage"}
    buffers, cameras = [], {}
    with console.status("rendering each map's depth at its training cameras (fusion's coverage rule)"):
        for path, gmap, (cams, why) in zip(paths, maps, training):
            cameras[str(path)] = len(cams.c2w) if cams is not None else why
            buffers.append(None if cams is None else depth_buffers(
                gmap, cams.c2w, cams.K, cams.size, cfg.fusion.coverage_resolution, device=cfg.device))
    if sum(b is not None for b in buffers) < 2:
        console.print("fusion: the overlap is decided by the dedupe radius alone (the coverage rule needs the "
                      "training cameras of two maps: " + "; ".join(f"{p}: {c if isinstance(c, str) else f'{c} cameras'}"
                                                               for p, c in cameras.items()) + ")")
        return maps, {"applied": False, "why": "training cameras of fewer than two maps", "cameras": cameras}
    T_ref = [Sim3.identity()] + [r.T_target_source for r in results]
    keep = best_seen(maps, T_ref, buffers, cfg.fusion.coverage_tolerance)
    dropped = {str(p): int((~k).sum()) for p, k in zip(paths, keep)}
    console.print("fusion: each place kept from the map whose training cameras saw it in more views; dropped "
                  + ", ".join(f"{n:,} of {len(m):,} from {p}" for (p, n), m in zip(dropped.items(), maps)))
    return [m.select(torch.nonzero(k).squeeze(-1)) for m, k in zip(maps, keep)], {
        "applied": True, "cameras": cameras, "dropped": dropped, "tolerance": cfg.fusion.coverage_tolerance}


def run(cfg: RegisterConfig, console: Optional[Console] = None) -> dict:
    """Registers and fuses; returns the transform.json document. Raises RegisterError (a SystemExit)."""
    console = console or Console()
    t_start = time.perf_counter()
    try:
        device = torch.device(cfg.device)
    except RuntimeError:
        raise RegisterError(f"--device {cfg.device!r} is not a torch device (cpu, cuda, cuda:1, ...)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RegisterError(f"--device {cfg.device}, but CUDA is not available here (use --device cpu)")
    if min(cfg.view_width, cfg.view_height, cfg.dataset_views) < 1:
        raise RegisterError(f"--view-width, --view-height and --dataset-views must be at least 1 (got "
                            f"{cfg.view_width}, {cfg.view_height}, {cfg.dataset_views})")
    paths = _input_paths(cfg)
    _check_output_dir(cfg.output_dir, paths)
    ground_truth = _read_ground_truth(cfg.gt_transform) if cfg.gt_transform else None
    maps = []
    for p in paths:
        try:
            with console.status(f"reading {p}"):
                maps.append(read_map(p, drop_invalid=cfg.drop_invalid))
        except MapReadError as e:
            raise RegisterError(str(e)) from None
        why = unusable_reason(maps[-1])
        if why:
            raise RegisterError(f"{p}: the map {why}; nothing was written")
        console.print(f"read {p}: {len(maps[-1]):,} Gaussians"
                      + (f", '{maps[-1].encoder}' features" if maps[-1].features is not None else ", no features"))
        if maps[-1].extra.get("surfels"):
            console.print(f"{p}: a 2D Gaussian Splatting map (two scales): its surfels are read as flat 3D Gaussians")
        rounding = maps[-1].extra.get("position_rounding", 0.0)
        if rounding and rounding > 1e-4 * (extent := maps[-1].robust_extent()):
            console.print(f"[yellow]{p}: its double-precision positions, read as float32, moved by up to "
                          f"{rounding:.3g} ({rounding / extent:.2%} of the map's extent): the map lies far from its "
                          f"origin; moved nearer it, it keeps its detail")
    training = [map_training_cameras(p) for p in paths]
    content = [content_mask(m, cfg.content) for m in maps]
    for p, m, (mask, info) in zip(paths, maps, content):
        if mask is not None:
            console.print(f"{p}: a sparse background surrounds it (its densely packed Gaussians span "
                          f"{info['extent_ratio']:.0%} of its extent): registering the box of its smaller half alone, "
                          f"{info['kept']:,} of {len(m):,} Gaussians")
    regions = [m if mask is None else m.select(mask) for m, (mask, _) in zip(maps, content)]
    if cfg.coarse.route != "geometric":
        lifted = _with_features(regions, cfg, console, training)
        # Lifted features reach the Gaussians outside a content box too, for the fused map.
        maps = [new if mask is None else m if new is old else with_features_of(m, new, mask)
                for m, old, new, (mask, _) in zip(maps, regions, lifted, content)]
        regions = lifted
    coarse = replace(cfg.coarse, method=cfg.method, seed=cfg.seed, device=cfg.device,
                     extract=replace(cfg.coarse.extract, queries=tuple(cfg.queries)))
    relevancy = _relevancy_fn(maps[0].encoder, cfg.queries) if cfg.queries else None

    target, results = regions[0], []
    seen: dict = {}  # the maps' free-space renders: the reference's ('target') serve every map registered to it
    for path, source, (cams, _) in zip(paths[1:], regions[1:], training[1:]):
        with console.status(f"{path.name} → {paths[0].name}") as st:
            try:
                seen.pop("source", None)
                res = register_pair(source, target, coarse, lambda stage: st.update(f"{path.name} → {paths[0].name}: {stage}"),
                                    relevancy, replace(cfg.fine_stage, device=cfg.device) if cfg.fine else None,
                                    (cams, training[0][0]), seen)
            except RegistrationError as e:
                raise RegisterError(f"{path} → {paths[0]}: {e}; nothing was written") from None
        for name, r in res.routes.items():
            sup = r["support"]
            line = f"  {name} route: " + ("trusted" if r["trusted"] else "not trusted")
            if "inlier_fraction" in sup:
                line += f", {sup['inlier_fraction']:.1%} of pairs agree, coverage {sup['coverage_fraction']:.0%}"
            if sup.get("depth_pixels"):
                line += f", depth agreement {sup['depth_agreement']:.0%} of {sup['depth_pixels']:,} pixels"
            console.print(line + ("" if r["trusted"] else f" ({r['reason']})"))
        if res.support.get("contest"):
            console.print(f"  {describe(res.support['contest'])}")
        if res.fine:
            f = res.fine
            console.print(f"  fine stage: {'refined' if f['refined'] else 'coarse kept'}, "
                          f"{'confirmed' if f['confirmed'] else 'not confirmed'} ({f['render_agreement']:.0%} of the "
                          f"overlap's pixels agree, {f['views'].get('kept', 0)} views, {f['views'].get('from', 'planned')}), "
                          f"{res.seconds['fine']:.1f} s: {f['reason']}")
        console.print(f"{path.name} → {paths[0].name}: the {res.route} route wins, scale {res.T_target_source.s:.4g}, "
                      f"{res.seconds['total']:.1f} s")
        if not res.trusted and not cfg.force:
            raise RegisterError(f"{path} → {paths[0]}: not trusted: {res.reason}. Nothing was written "
                                f"(--force writes it anyway)")
        results.append(res)

    kept, coverage = _best_seen(paths, maps, results, cfg, console, training)
    fused, duplicates = kept[0], 0
    for source, res in zip(kept[1:], results):
        fused, dropped = fuse(fused, source, res.T_target_source, cfg.fusion, cfg.device)
        duplicates += dropped
    fused = replace(fused, source=f"fused({', '.join(str(p) for p in paths)})")

    out = cfg.output_dir
    out.mkdir(parents=True, exist_ok=True)
    staging = out / f".siren-staging-{os.getpid()}"
    run_dir = None
    try:
        staging.mkdir()
        pairs = []
        with console.status("rendering before/after pictures"):
            for k, (path, source, res) in enumerate(zip(paths[1:], regions[1:], results), start=1):
                T_coarse = Sim3.from_dict(res.fine["T_target_source_coarse"]) if res.fine.get("refined") else None
                pics = overlap_pictures(target, source, res.T_target_source, staging, f"pair{k}",
                                        cfg.view_width, cfg.view_height, T_coarse=T_coarse)
                T_data = in_data_frames(res.T_target_source, source.extra, target.extra)
                pairs.append({
                    "source": str(path), "target": str(paths[0]),
                    "T_target_source": res.T_target_source.to_dict(),
                    "T_target_source_data_frames": None if T_data is None else T_data.to_dict(),
                    "trusted": res.trusted, "reason": res.reason, "route": res.route, "rule": res.rule,
                    "counts": res.counts, "support": res.support, "routes": res.routes, "seconds": res.seconds,
                    "fine": res.fine or None, "pictures": pics,
                })
                if ground_truth is not None:
                    pairs[-1]["errors"] = _stage_errors(ground_truth, res, source, target)
        with console.status("writing the fused map (.ply and nerfstudio run)"):
            write_ply(fused, staging / "fused.ply")
            config = write_nerfstudio_run(fused, out, cfg.experiment, n_views=cfg.dataset_views,
                                          width=cfg.view_width, height=cfg.view_height)
            run_dir = config.parent
            # What ns-siren-finetune needs, in the run folder so that it travels with the run.
            submaps = [Submap(Path(p).resolve(), Sim3.identity() if k == 0 else results[k - 1].T_target_source,
                              len(m), str(p)) for k, (p, m) in enumerate(zip(paths, maps))]
            record = write_fused_record(FusedRecord(submaps, 0, cfg.drop_invalid, (out / "transform.json").resolve()),
                                        run_dir)
        fused_info = {"gaussians": len(fused), "duplicates_dropped": duplicates, "coverage": coverage,
                      "config": str(config),
                      "ply": str(out / "fused.ply"), "record": str(record)}
        doc = {
            "siren_ns_version": package_version("siren-ns"),
            "method": "SIREN-R" if cfg.method == "r" else "SIREN-NR",
            "fine": cfg.fine,
            "encoder": maps[0].encoder,
            "reference": str(paths[0]),
            "inputs": [{"path": str(p), "gaussians": len(m), "lifted": m.extra.get("lifted"), "content": c}
                       for p, m, (_, c) in zip(paths, maps, content)],
            "frames": "T_target_source maps the source map's model coordinates into the target's; "
                      "T_target_source_data_frames does so between the runs' original data frames",
            "pairs": pairs,
            "fused": fused_info,
            "seconds": time.perf_counter() - t_start,
        }
        if len(pairs) == 1:
            doc["T_target_source"] = pairs[0]["T_target_source"]
        write_json_atomic(staging / "transform.json", doc)
        write_text_atomic(staging / "report.md", report_markdown("SIREN registration", pairs, fused_info))
        for f in staging.iterdir():
            os.replace(f, out / f.name)
    except BaseException:
        if run_dir is not None:
            shutil.rmtree(run_dir, ignore_errors=True)
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    console.print(f"wrote {out}/transform.json, report.md, fused.ply ({len(fused):,} Gaussians) and the run "
                  f"{config}\n  ns-viewer --load-config {config}")
    return doc


def entrypoint() -> None:
    run(tyro.cli(RegisterConfig))


if __name__ == "__main__":
    entrypoint()
