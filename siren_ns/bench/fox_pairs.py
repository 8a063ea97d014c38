"""Real registration pairs from the fox capture: two robots' maps of one place with a known transform.

The capture's frames are split along their sequence (first half, second half, optionally sharing some
photos); each part becomes its own nerfstudio dataset (transforms.json plus links to the images), the
second part's poses moved into a frame of its own by a seeded Sim(3) `T_moved_capture`, and each part is
trained as a semantic-splatfacto run seeded with points triangulated from its own photos.

Ground truth. The first run's data frame is the capture's, the second's is the moved one, so between the
runs' data frames T_target_source = T_moved_capture⁻¹ (target = first part). That is what
`ns-siren-register` writes as `T_target_source_data_frames` (it composes each run's
dataparser_transforms.json), whatever normalisation the runs used.

    scripts/make_fox_pairs.py --out bench_out/fox_pairs
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import torch

from siren_ns.geometry.sim3 import Sim3
from siren_ns.io.atomic import write_text_atomic

REPO = Path(__file__).resolve().parents[2]


def default_fox_capture() -> Path:
    """$SIREN_FOX_DATA, else ../shared/data/fox beside the repository."""
    return Path(os.environ.get("SIREN_FOX_DATA", REPO.parent / "shared" / "data" / "fox"))


class FoxPairError(SystemExit):
    """Bad input (capture missing or malformed, impossible split): one line naming the file or setting."""

    def __init__(self, message: str):
        super().__init__(f"fox pairs: {message}")


@dataclass
class FoxPairConfig:
    """One fox registration pair: split, move, train both parts, write the ground truth."""

    capture: Path = field(default_factory=default_fox_capture)
    """The fox capture: transforms.json (one shared intrinsics block) with images/ and images_<n>/."""
    out: Path = Path("bench_out/fox_pairs")
    """Output folder; the pair goes to out/<name>/."""
    name: Optional[str] = None
    """Sub-folder of this pair; default 'split' without shared photos, 'shared<K>' with K."""
    shared_frames: int = 0
    """Photos in both parts: the first part is frames [0, (n+K)/2), the second [(n−K)/2, n)."""
    seed: int = 0
    """Seed of the second part's Sim(3) (its rotation and translation direction)."""
    scale: float = 2.5
    """Scale of the second part's frame relative to the capture's."""
    translation: float = 40.0
    """Length of the second part's translation, in capture units (the capture's cameras are ~5 from its origin)."""
    steps: int = 400
    """Training iterations per run."""
    downscale: int = 8
    """Training images: the capture's images_<downscale>/ (1: images/)."""
    device: str = "cpu"
    """Training device: 'cpu' or 'cuda'."""
    densify: bool = False
    """splatfacto's densification (split, clone, cull; from step 500 every 100). Off on a CPU: a few hundred
    steps there do not reach it usefully and its growth phase costs seconds per step."""
    normalise: bool = False
    """nerfstudio's pose normalisation (orientation 'up', centring on the poses, auto-scale) in both runs.
    Off: each run's frame is its data frame (the hard case: any rotation, scale and translation remain)."""
    encoder: str = "xfeat"
    """2D feature encoder of the semantic field."""
    triangulation_images: str = "images"
    """Capture folder the seed points are triangulated from (full-resolution photos by default)."""
    triangulation_max_side: int = 960
    """Photos are shrunk to this longer side before SIFT."""
    feature_cache: Optional[Path] = None
    """Feature and point cache; default ~/.cache/siren_ns/features (keyed by content, so shared safely)."""
    plain_ply: bool = True
    """Also write the second map as a plain 3DGS .ply without its feature columns (features then get lifted)."""
    sh_degree: int = 3
    """SH degree of the runs."""
    holdout_every: int = 0
    """Hold every k-th photo (index % k == k // 2) out of every run, to measure maps at real photos none was
    trained on; 0: none held out."""
    reference_run: bool = False
    """Also train a run on all photos but the held-out ones, unmoved: what one robot mapping everything gets,
    the reference a fused map is measured against."""


@dataclass
class FoxPair:
    """A built pair: paths and the ground truth."""

    root: Path
    """The pair's folder."""
    target_config: Path
    """First part's run (config.yml): the target."""
    source_config: Path
    """Second part's run, in the moved frame: the source."""
    source_plain_ply: Optional[Path]
    """The source map as a plain .ply (no features), or None."""
    T_target_source: Sim3
    """Ground truth between the runs' data frames (target = first part)."""
    info: dict
    """What pair.json holds."""


def gpu_preset(cfg: FoxPairConfig) -> FoxPairConfig:
    """The settings for a GPU machine: CUDA, images_4, 5000 steps, densification on, poses normalised
    (splatfacto's densification thresholds are in world units, tuned for normalised poses)."""
    from dataclasses import replace

    return replace(cfg, device="cuda", downscale=4, steps=5000, densify=True, normalise=True)


# --- the split and the move -----------------------------------------------------------------------


def split_frames(n: int, shared: int) -> tuple[list[int], list[int]]:
    """Indices of two parts of an n-frame sequence sharing `shared` frames: [0, (n+K)/2) and [(n−K)/2, n)."""
    if not 0 <= shared <= n - 4:
        raise FoxPairError(f"shared_frames must be in [0, {n - 4}] for a {n}-frame capture, got {shared}")
    lo = (n - shared) // 2
    return list(range(0, lo + shared)), list(range(lo, n))


def heldout_frames(n: int, every: int) -> set[int]:
    """Indices i of an n-frame sequence with i % every == every // 2 (none for every = 0)."""
    if every < 0 or every == 1:
        raise FoxPairError(f"holdout_every must be 0 (none) or at least 2, got {every}")
    return set(range(every // 2, n, every)) if every else set()


def random_sim3(seed: int, scale: float, translation: float) -> Sim3:
    """A seeded Sim(3): uniform random rotation, the given scale, a translation of the given length in a
    uniform random direction."""
    from siren_ns.geometry.quaternions import quat_to_rotmat

    if not (math.isfinite(scale) and scale > 0):
        raise FoxPairError(f"scale must be finite and positive, got {scale}")
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(4, generator=g, dtype=torch.float64)
    d = torch.randn(3, generator=g, dtype=torch.float64)
    return Sim3(scale, quat_to_rotmat(q / q.norm()), translation * d / d.norm())


def move_frames(frames: list[dict], T: Sim3) -> list[dict]:
    """Copies of nerfstudio frames with their camera-to-world poses carried by T (the scene moves with
    them, so every image stays valid). Rotation R·R_c, centre s·R·c + t; OpenGL axes are unaffected."""
    out = []
    for f in frames:
        c2w = torch.tensor(f["transform_matrix"], dtype=torch.float64)
        out.append({**f, "transform_matrix": T.apply_to_poses(c2w).tolist()})
    return out


def read_capture(capture: Path) -> dict:
    """The capture's transforms.json, checked: frames with file_path and a 4x4 transform_matrix."""
    path = Path(capture) / "transforms.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FoxPairError(f"{path}: file does not exist (set --capture or $SIREN_FOX_DATA)") from None
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise FoxPairError(f"{path}: not readable JSON ({e})") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise FoxPairError(f"{path}: no 'frames' list")
    for i, f in enumerate(frames):
        m = f.get("transform_matrix") if isinstance(f, dict) else None
        if not isinstance(f, dict) or "file_path" not in f or torch.tensor(m or []).shape != (4, 4):
            raise FoxPairError(f"{path}: frame {i} lacks a file_path or a 4x4 transform_matrix")
    return meta


def image_folder(downscale: int) -> str:
    return "images" if downscale == 1 else f"images_{downscale}"


def write_part(capture: Path, meta: dict, indices: list[int], T: Optional[Sim3], out_dir: Path,
               folders: tuple[str, ...]) -> Path:
    """One part as a nerfstudio dataset: transforms.json (the capture's intrinsics, the chosen frames,
    poses moved by T when given) and symlinks to the chosen photos in each of `folders`. -> transforms.json"""
    frames = [meta["frames"][i] for i in indices]
    if T is not None:
        frames = move_frames(frames, T)
    for folder in folders:
        (out_dir / folder).mkdir(parents=True, exist_ok=True)
        for f in frames:
            name = Path(f["file_path"]).name
            src = (Path(capture) / folder / name).resolve()
            if not src.is_file():
                raise FoxPairError(f"{src}: image file does not exist")
            link = out_dir / folder / name
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(src)
    part = {k: v for k, v in meta.items() if k not in ("frames", "ply_file_path")}
    part["frames"] = frames
    path = out_dir / "transforms.json"
    write_text_atomic(path, json.dumps(part, indent=2))
    return path


# --- training -------------------------------------------------------------------------------------


def train_config(cfg: FoxPairConfig, data: Path, runs: Path, experiment: str):
    """semantic-splatfacto's TrainerConfig for one part (seeded by triangulated points)."""
    from siren_ns.bench.training import small_train_config
    from siren_ns.method.datamanager import default_feature_cache

    cache = Path(cfg.feature_cache) if cfg.feature_cache else default_feature_cache()
    no_refine = {} if cfg.densify else {"warmup_length": 10 * cfg.steps + 10}
    tc = small_train_config(data, runs, steps=cfg.steps, cache_dir=cache, sh_degree=cfg.sh_degree,
                            random_init=False, hash_log2_size=17, hash_levels=16, hash_max_res=1024, **no_refine)
    tc.experiment_name = experiment
    tc.machine.device_type = cfg.device
    dm = tc.pipeline.datamanager
    dm.encoder = cfg.encoder
    dm.triangulate_points = True
    dm.triangulation.image_folder = cfg.triangulation_images
    dm.triangulation.max_image_side = cfg.triangulation_max_side
    dm.scene_box_from_points = True
    dp = dm.dataparser
    dp.downscale_factor = cfg.downscale
    dp.eval_mode = "all"  # a robot maps with all its photos
    if cfg.normalise:
        dp.orientation_method, dp.center_method, dp.auto_scale_poses = "up", "poses", True
    if cfg.densify:  # splatfacto's own schedule
        tc.pipeline.model.warmup_length = 500
        tc.pipeline.model.refine_every = 100
    return tc


def train_part(cfg: FoxPairConfig, data: Path, runs: Path, experiment: str) -> tuple[Path, dict]:
    """Train one part. -> (config.yml of the run, {seconds, gaussians, seed_points})"""
    from siren_ns.bench.training import train

    tc = train_config(cfg, data, runs, experiment)
    t0 = time.perf_counter()
    trainer = train(tc)
    seconds = time.perf_counter() - t0
    seeds = trainer.pipeline.datamanager.train_dataparser_outputs.metadata["points3D_xyz"]
    return trainer.base_dir / "config.yml", {"train_seconds": round(seconds, 1), "seed_points": len(seeds),
                                             "gaussians": trainer.pipeline.model.num_points, "steps": cfg.steps,
                                             "device": cfg.device}


def write_plain_ply(config: Path, path: Path) -> Path:
    """The run's Gaussians as a plain 3DGS .ply, feature columns dropped."""
    from siren_ns.io import read_map, write_ply

    write_ply(read_map(config).without_features(), path)
    return path


def build_pair(cfg: FoxPairConfig) -> FoxPair:
    """Split, move, write both datasets, train both runs, write the plain .ply and pair.json."""
    capture = Path(cfg.capture)
    meta = read_capture(capture)
    n = len(meta["frames"])
    first, second = split_frames(n, cfg.shared_frames)
    heldout = heldout_frames(n, cfg.holdout_every)
    first, second = [i for i in first if i not in heldout], [i for i in second if i not in heldout]
    T_moved_capture = random_sim3(cfg.seed, cfg.scale, cfg.translation)
    root = Path(cfg.out) / (cfg.name or ("split" if cfg.shared_frames == 0 else f"shared{cfg.shared_frames}"))
    folders = tuple(dict.fromkeys((image_folder(cfg.downscale), cfg.triangulation_images)))
    data_a = write_part(capture, meta, first, None, root / "data_target", folders).parent
    data_b = write_part(capture, meta, second, T_moved_capture, root / "data_source", folders).parent
    target, info_a = train_part(cfg, data_a, root / "runs", "fox_target")
    source, info_b = train_part(cfg, data_b, root / "runs", "fox_source")
    ply = write_plain_ply(source, root / "source_plain.ply") if cfg.plain_ply else None
    reference = None
    if cfg.reference_run:
        kept = [i for i in range(n) if i not in heldout]
        data_r = write_part(capture, meta, kept, None, root / "data_reference", folders).parent
        reference_config, info_r = train_part(cfg, data_r, root / "runs", "fox_reference")
        reference = {"config": str(reference_config.resolve()), "data": str(data_r.resolve()),
                     "frames": [Path(meta["frames"][i]["file_path"]).name for i in kept], **info_r}
    T_gt = T_moved_capture.inverse()
    names = [Path(f["file_path"]).name for f in meta["frames"]]
    info = {
        "target": {"config": str(target.resolve()), "data": str(data_a.resolve()), "frames": [names[i] for i in first],
                   **info_a},
        "source": {"config": str(source.resolve()), "data": str(data_b.resolve()), "frames": [names[i] for i in second],
                   "plain_ply": None if ply is None else str(ply.resolve()), **info_b},
        "shared_frames": cfg.shared_frames,
        "heldout_frames": [names[i] for i in sorted(heldout)],
        "reference": reference,
        "T_target_source_data_frames": T_gt.to_dict(),
        "T_source_capture": T_moved_capture.to_dict(),
        "note": "T_target_source_data_frames maps the source run's data frame (moved poses) into the target's "
                "(the capture's); compare ns-siren-register's transform.json key of the same name.",
        "settings": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
    }
    write_text_atomic(root / "pair.json", json.dumps(info, indent=2) + "\n")
    return FoxPair(root=root, target_config=target, source_config=source, source_plain_ply=ply,
                   T_target_source=T_gt, info=info)


def read_pair(path: Path) -> FoxPair:
    """A pair written by build_pair, from its pair.json (or the folder holding it)."""
    path = Path(path)
    if path.is_dir():
        path = path / "pair.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
        T = Sim3.from_dict(info["T_target_source_data_frames"])
        ply = info["source"].get("plain_ply")
        return FoxPair(root=path.parent, target_config=Path(info["target"]["config"]),
                       source_config=Path(info["source"]["config"]), source_plain_ply=None if ply is None else Path(ply),
                       T_target_source=T, info=info)
    except FileNotFoundError:
        raise FoxPairError(f"{path}: file does not exist") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise FoxPairError(f"{path}: not a pair.json written by build_pair ({type(e).__name__}: {e})") from None


def training_cameras(pair: FoxPair, plain_source: bool = False) -> tuple:
    """(source's, target's) training cameras, as ns-siren-register reads them for the pair's runs (None where a
    map has none: the plain .ply brings none). plain_source: the source as its plain .ply."""
    from siren_ns.io.training_cameras import map_training_cameras

    source = pair.source_plain_ply if plain_source else pair.source_config
    return (None if source is None else map_training_cameras(source)[0]), map_training_cameras(pair.target_config)[0]


def score(T_est: Sim3, pair: FoxPair) -> dict:
    """RE (°), TE (% of the target's robust extent, over the source map's Gaussians), SE (%) of an estimate
    of T_target_source between the runs' data frames."""
    from siren_ns.geometry.metrics import registration_errors
    from siren_ns.io import read_map
    from siren_ns.geometry.frames import model_from_data

    src, tgt = read_map(pair.source_config), read_map(pair.target_config)
    # the maps' means are in their model frames: bring them to the data frames
    to_data_src = model_from_data(src.extra["dataparser_transforms"]).inverse()
    to_data_tgt = model_from_data(tgt.extra["dataparser_transforms"]).inverse()
    x_src = to_data_src.apply(src.means.double())
    lo, hi = tgt.transformed(to_data_tgt).robust_box()
    return registration_errors(T_est, pair.T_target_source, x_src, (hi - lo).norm().item())


# --- registering a pair with ns-siren-register --------------------------------------------------------


def _dataparser_extra(config: Path) -> dict:
    p = Path(config).parent / "dataparser_transforms.json"
    return {"dataparser_transforms": json.loads(p.read_text(encoding="utf-8"))} if p.is_file() else {}


def estimate_in_data_frames(pair_doc: dict, pair: FoxPair) -> Sim3:
    """T_target_source between the runs' data frames from one entry of transform.json's "pairs": its
    T_target_source_data_frames, or (a .ply source has no dataparser transform) its model-frame estimate
    composed with the source run's and target run's dataparser transforms."""
    from siren_ns.geometry.frames import in_data_frames

    if pair_doc.get("T_target_source_data_frames"):
        return Sim3.from_dict(pair_doc["T_target_source_data_frames"])
    T = Sim3.from_dict(pair_doc["T_target_source"])
    T_data = in_data_frames(T, _dataparser_extra(pair.source_config), _dataparser_extra(pair.target_config))
    return T if T_data is None else T_data


def register(pair: FoxPair, output_dir: Path, source: str = "run", extra_args: tuple[str, ...] = ("--force",),
             timeout: float = 3600) -> dict:
    """Run ns-siren-register on the pair (source: 'run' for the second run, 'ply' for its plain .ply; the
    target is the first run) and score its result against the ground truth.
    -> {RE_deg, TE_pct, SE_pct, trusted, route, reason, inlier_fraction, coverage_fraction, seconds, ...}"""
    import subprocess
    import sys

    src = pair.source_config if source == "run" else pair.source_plain_ply
    if src is None:
        raise FoxPairError(f"{pair.root}: the pair has no plain .ply (build it with plain_ply on)")
    # the module rather than the console script: a machine with the package only on PYTHONPATH has no script
    cmd = [sys.executable, "-m", "siren_ns.cli.register", "--source", str(src), "--target", str(pair.target_config), "--output-dir", str(output_dir),
           *extra_args]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    seconds = time.perf_counter() - t0
    out = {"command": " ".join(cmd), "returncode": proc.returncode, "wall_seconds": round(seconds, 1),
           "log": (proc.stdout + proc.stderr)[-4000:]}
    doc_path = Path(output_dir) / "transform.json"
    if proc.returncode != 0 or not doc_path.is_file():
        return out
    doc = json.loads(doc_path.read_text(encoding="utf-8"))["pairs"][0]
    out.update(score(estimate_in_data_frames(doc, pair), pair))
    sup = doc.get("support") or {}
    out.update({"trusted": doc.get("trusted"), "route": doc.get("route"), "reason": doc.get("reason"),
                "inlier_fraction": sup.get("inlier_fraction"), "coverage_fraction": sup.get("coverage_fraction"),
                "support": sup, "routes": {k: {"trusted": v.get("trusted"), "support": v.get("support")}
                                           for k, v in (doc.get("routes") or {}).items()},
                "stage_seconds": doc.get("seconds")})
    return out
