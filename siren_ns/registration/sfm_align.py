"""The paper's route for the fine photometric stage: one structure-from-motion over the renders of both maps.

Both maps (group 0: the target; group 1: the source already moved by the coarse Sim(3)) are rendered at known
poses; SIFT keypoints and matches on those renders (computed by the caller) go into one COLMAP database with one
shared PINHOLE camera whose intrinsics stay fixed. pycolmap verifies the pairs geometrically and runs incremental
mapping with bundle adjustment, which poses every registered image in one arbitrary frame A. For each group g a
closed-form Umeyama fit from the reconstructed camera centres to the known ones gives T_g_A, and the residual
registration is T_0_1 = T_0_A ∘ T_1_A⁻¹ (group-1 coordinates to group-0 coordinates).
"""

from __future__ import annotations

import contextlib
import math
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.closed_form import solve_sim3

MIN_CENTRE_SPREAD_RATIO = 1e-3
"""Smallest ratio of the second to the first singular value of a group's centred camera centres: below it the
centres are (nearly) collinear and the Umeyama rotation about their line is undetermined."""


@dataclass
class SfmConfig:
    """Structure from motion over the renders of both maps (pycolmap incremental mapping)."""

    min_images_per_group: int = 3
    """Fewest registered images of each group for the model to be used (at least 3 non-collinear centres)."""
    min_points: int = 50
    """Fewest 3D points in the model used."""
    min_shared_points: int = 100
    """Fewest 3D points of the model observed by images of both groups: fewer, and the link between the groups
    (the whole answer) rests on too little. Models glued together by random cross-group matches (with
    `calibrated_pairs_only` off) share 10 to 65 points in the tests, a genuine one shares nearly all of its points."""
    min_shared_fraction: float = 0.1
    """Fewest 3D points observed by both groups, as a fraction of the model's points (under 0.08 for glued models
    in the tests; lower it for maps that overlap little)."""
    max_centre_residual_ratio: float = 0.05
    """Largest `centre_residual` accepted, as a fraction of the RMS spread of group 0's registered camera centres
    about their mean: more, and the reconstruction does not agree with the known poses up to a similarity (a
    distorted model, or wrong known poses). Two blocks each rigid but wrongly linked pass this test: the shared
    point guards are what catch those."""
    min_pair_matches: int = 15
    """Fewest matches (before verification) for an image pair to be written to the database at all."""
    verify_max_error: float = 4.0
    """RANSAC threshold of the two-view geometric verification, in pixels."""
    verify_min_inliers: int = 15
    """Fewest inlier matches for a pair to count as verified (and fewest matches for the mapper to use it)."""
    verify_confidence: float = 0.999
    """RANSAC confidence of the two-view verification."""
    verify_max_trials: int = 2000
    """Most RANSAC trials per pair in the two-view verification."""
    calibrated_pairs_only: bool = True
    """Drop verified pairs that COLMAP explains only by a fundamental matrix (UNCALIBRATED): with the intrinsics
    known a genuine pair fits an essential matrix or a homography, while random matches often fit an F."""
    init_min_inliers: int = 100
    """Fewest verified inliers of the mapper's initial image pair."""
    init_min_tri_angle: float = 16.0
    """Smallest median triangulation angle of the mapper's initial pair, in degrees."""
    abs_pose_min_inliers: int = 30
    """Fewest 2D-3D inliers to register a further image."""
    max_reproj_error: float = 4.0
    """Observations with a larger reprojection error (pixels) are filtered out of the model."""
    ba_local_max_iterations: int = 25
    """Most solver iterations of each local bundle adjustment."""
    ba_global_max_iterations: int = 50
    """Most solver iterations of each global bundle adjustment."""
    max_runtime_seconds: int = 120
    """The mapper stops after this long (≤ 0: no limit)."""
    threads: int = 2
    """CPU threads for verification and mapping."""
    seed: int = 0
    """Random seed of RANSAC and of the mapper."""
    quiet: bool = True
    """Silence COLMAP's info and warning log lines while running."""


@dataclass
class SfmResult:
    """What `sfm_align` found."""

    T_0_1: Sim3 | None
    """Group-1 (moved source) coordinates to group-0 (target) coordinates; None on failure."""
    reason: str
    """'ok' or why there is no transform."""
    registered: tuple[int, int]
    """Images registered of group 0 and of group 1 in the model used (or the best model seen)."""
    points: int
    """3D points in the model used."""
    reprojection_error: float
    """Mean reprojection error of the model used, in pixels (nan without a model)."""
    centre_residual: float
    """RMS distance between the reconstructed camera centres mapped by the two Umeyama fits and the known ones,
    over both groups, in group-0 units (nan without a transform)."""
    seconds: float
    """Wall-clock time of the call."""


def _calibrated_configs():
    import pycolmap

    c = pycolmap.TwoViewGeometryConfiguration
    return {int(c.CALIBRATED), int(c.PLANAR), int(c.PANORAMIC), int(c.PLANAR_OR_PANORAMIC)}  # config is an int


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[Sim3, np.ndarray]:
    """Closed-form Sim(3) with dst ≈ s R src + t. src, dst: [N, 3] -> (T_dst_src, residual norms [N])."""
    p = torch.as_tensor(src, dtype=torch.float64)[None]
    q = torch.as_tensor(dst, dtype=torch.float64)[None]
    s, R, t = solve_sim3(p, q)
    T = Sim3(s[0].item(), R[0], t[0])
    res = (T.apply(p[0]) - q[0]).norm(dim=-1).numpy()
    return T, res


@contextlib.contextmanager
def _colmap_log_level(quiet: bool):
    import pycolmap

    if not quiet:
        yield
        return
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(pycolmap.logging.Level.ERROR.value)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _unique_matches(m: np.ndarray) -> np.ndarray:
    """Keep the first match of every keypoint on either side (COLMAP warns on, and drops, duplicates)."""
    if len(m) == 0:
        return m
    _, first0 = np.unique(m[:, 0], return_index=True)
    m = m[np.sort(first0)]
    _, first1 = np.unique(m[:, 1], return_index=True)
    return m[np.sort(first1)]


def _fail(reason: str, t0: float, registered=(0, 0), points: int = 0, reproj: float = math.nan) -> SfmResult:
    return SfmResult(None, reason, (int(registered[0]), int(registered[1])), int(points), float(reproj), math.nan,
                     time.perf_counter() - t0)


def _as_keypoints(kp) -> np.ndarray:
    """[K, 2] float32 (x, y); wider arrays (COLMAP's [K, 4] or [K, 6] with shape) keep their first two columns."""
    kp = np.asarray(kp, dtype=np.float32)
    if kp.size == 0:
        return kp.reshape(0, 2)
    return np.ascontiguousarray(kp[:, :2]) if kp.ndim == 2 and kp.shape[1] > 2 else kp


def _check_inputs(keypoints, matches, group, c2w, K) -> None:
    V = len(keypoints)
    if group.shape != (V,):
        raise ValueError(f"group must have shape [{V}], got {group.shape}")
    if not np.isin(group, (0, 1)).all():
        raise ValueError("group must hold only 0 and 1")
    if c2w.shape != (V, 4, 4):
        raise ValueError(f"c2w must have shape [{V}, 4, 4], got {c2w.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape [3, 3], got {K.shape}")
    for i, kp in enumerate(keypoints):
        if kp.ndim != 2 or kp.shape[1] != 2:
            raise ValueError(f"keypoints[{i}] must have shape [K, 2], got {kp.shape}")
    for (i, j), m in matches.items():
        if not (0 <= i < V and 0 <= j < V) or i == j:
            raise ValueError(f"bad image pair {(i, j)} for {V} images")
        if m.ndim != 2 or m.shape[1] != 2:
            raise ValueError(f"matches[{(i, j)}] must have shape [M, 2], got {m.shape}")
        if len(m) and (m.min() < 0 or m[:, 0].max() >= len(keypoints[i]) or m[:, 1].max() >= len(keypoints[j])):
            raise ValueError(f"matches[{(i, j)}] index keypoints out of range")


def sfm_align(keypoints: list[np.ndarray], matches: dict[tuple[int, int], np.ndarray], group: np.ndarray,
              c2w: np.ndarray, K: np.ndarray, width: int, height: int, cfg: SfmConfig,
              workdir: Path | None = None) -> SfmResult:
    """Residual Sim(3) between the frames of two groups of rendered images, through one structure from motion.

    keypoints[i]: [K_i, 2] float32 pixel coordinates (x, y) of image i, COLMAP convention (centre of the
    top-left pixel at (0.5, 0.5)); matches[(i, j)]: [M, 2] int indices into keypoints[i], keypoints[j] (i < j),
    between any images (cross-group pairs and same-group pairs); group: [V] 0 or 1; c2w: [V, 4, 4] known
    camera-to-world of each image in its own group's frame, OpenCV axes (x right, y down, z forward);
    K: [3, 3] shared intrinsics. workdir: where the database goes (default: a temporary folder, removed).
    Keypoint arrays wider than 2 columns (COLMAP's [K, 4] with scale and orientation) use their first two.

    Returns an `SfmResult` whose T_0_1 maps group-1 coordinates to group-0 coordinates, or T_0_1 None with the
    reason (too few matches, no model, too few images of a group registered, too few points or too few seen by both
    groups, degenerate centres, a reconstruction that disagrees with the known poses). Malformed inputs raise
    ValueError.
    """
    t0 = time.perf_counter()
    keypoints = [_as_keypoints(kp) for kp in keypoints]
    group = np.asarray(group).astype(np.int64).reshape(-1)
    c2w = np.asarray(c2w, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    matches = {k: np.asarray(m, dtype=np.int64).reshape(-1, 2) if np.size(m) == 0 else np.asarray(m, dtype=np.int64)
               for k, m in matches.items()}
    _check_inputs(keypoints, matches, group, c2w, K)

    merged: dict[tuple[int, int], list[np.ndarray]] = {}
    for (i, j), m in matches.items():
        if i > j:
            i, j, m = j, i, m[:, ::-1]
        merged.setdefault((int(i), int(j)), []).append(m)
    need = max(cfg.min_pair_matches, cfg.verify_min_inliers)
    pairs = {ij: m for ij, ms in merged.items() if len(m := _unique_matches(np.concatenate(ms))) >= need}
    cross = sum(1 for i, j in pairs if group[i] != group[j])
    if not pairs:
        return _fail(f"too few matches: no image pair has ≥ {need}", t0)
    if cross == 0:
        return _fail("too few matches: no cross-group image pair has enough matches", t0)

    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="siren_sfm_") as tmp:
            return _run(keypoints, pairs, group, c2w, K, width, height, cfg, Path(tmp), t0)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    return _run(keypoints, pairs, group, c2w, K, width, height, cfg, workdir, t0)


def _run(keypoints, pairs, group, c2w, K, width, height, cfg: SfmConfig, workdir: Path, t0: float) -> SfmResult:
    import pycolmap

    calibrated_configs = _calibrated_configs()
    db_path = workdir / "database.db"
    image_dir = workdir / "images"  # the mapper wants a folder; no image is read with extract_colors off
    out_dir = workdir / "sparse"
    if db_path.exists():
        db_path.unlink()
    if out_dir.exists():
        shutil.rmtree(out_dir)
    image_dir.mkdir(exist_ok=True)
    out_dir.mkdir()

    with _colmap_log_level(cfg.quiet):
        # Database: one camera; images without rigs/frames (the mapper's database cache adds trivial ones).
        with pycolmap.Database.open(str(db_path)) as db:
            camera = pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height),
                                     params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], has_prior_focal_length=True)
            camera_id = db.write_camera(camera)
            image_ids = []
            for v, kp in enumerate(keypoints):
                image_id = db.write_image(pycolmap.Image(name=f"g{group[v]}_{v:05d}.png", camera_id=camera_id))
                db.write_keypoints(image_id, kp)
                image_ids.append(image_id)
            for (i, j), m in pairs.items():
                db.write_matches(image_ids[i], image_ids[j], np.ascontiguousarray(m, dtype=np.uint32))
        index_of = {image_id: v for v, image_id in enumerate(image_ids)}

        tvg = pycolmap.TwoViewGeometryOptions()
        tvg.min_num_inliers = cfg.verify_min_inliers
        tvg.detect_watermark = False  # renders carry no watermark; same-pose cross-group matches barely move
        tvg.ransac.max_error = cfg.verify_max_error
        tvg.ransac.confidence = cfg.verify_confidence
        tvg.ransac.max_num_trials = cfg.verify_max_trials
        tvg.ransac.random_seed = cfg.seed
        verifier = pycolmap.GeometricVerifierOptions()
        verifier.num_threads = cfg.threads
        try:
            pycolmap.geometric_verification(str(db_path), verifier, two_view_geometry_options=tvg)
        except Exception as e:  # noqa: BLE001 - any COLMAP failure becomes a reason
            return _fail(f"geometric verification failed: {e}", t0)
        dropped = 0
        with pycolmap.Database.open(str(db_path)) as db:
            pair_ids, geometries = db.read_two_view_geometries()
            verified = 0
            for pair_id, geometry in zip(pair_ids, geometries):
                if len(geometry.inlier_matches) == 0:
                    continue
                if cfg.calibrated_pairs_only and int(geometry.config) not in calibrated_configs:
                    db.delete_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id))
                    dropped += 1
                else:
                    verified += 1
        if verified == 0:
            return _fail(f"too few matches: no image pair survived geometric verification ({dropped} more fit "
                         "no calibrated geometry)", t0)

        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = cfg.threads
        opts.random_seed = cfg.seed
        opts.extract_colors = False
        opts.min_num_matches = cfg.verify_min_inliers
        opts.min_model_size = max(2, 2 * cfg.min_images_per_group)
        opts.multiple_models = True
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.ba_local_max_num_iterations = cfg.ba_local_max_iterations
        opts.ba_global_max_num_iterations = cfg.ba_global_max_iterations
        if cfg.max_runtime_seconds > 0:
            opts.max_runtime_seconds = int(cfg.max_runtime_seconds)
        opts.mapper.num_threads = cfg.threads
        opts.mapper.random_seed = cfg.seed
        opts.mapper.abs_pose_refine_focal_length = False
        opts.mapper.abs_pose_refine_extra_params = False
        opts.mapper.init_min_num_inliers = cfg.init_min_inliers
        opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle
        opts.mapper.abs_pose_min_num_inliers = cfg.abs_pose_min_inliers
        opts.mapper.filter_max_reproj_error = cfg.max_reproj_error
        opts.triangulation.random_seed = cfg.seed
        try:
            models = pycolmap.incremental_mapping(str(db_path), str(image_dir), str(out_dir), opts)
        except Exception as e:  # noqa: BLE001
            return _fail(f"incremental mapping failed: {e}", t0)

    if not models:
        return _fail(f"the mapper built no model ({verified} verified pairs)", t0)

    # The largest model holding enough images of both groups.
    best, best_counts, fallback, fallback_points = None, (0, 0), (0, 0), 0
    for rec in models.values():
        ids = [index_of[i] for i in rec.reg_image_ids()]
        counts = (int((group[ids] == 0).sum()), int((group[ids] == 1).sum()))
        if min(counts) > min(fallback) or (min(counts) == min(fallback) and sum(counts) > sum(fallback)):
            fallback, fallback_points = counts, rec.num_points3D()
        if min(counts) >= cfg.min_images_per_group and (best is None or sum(counts) > sum(best_counts)):
            best, best_counts = rec, counts
    if best is None:
        return _fail(f"too few images registered of a group: {fallback[0]} of group 0 and {fallback[1]} of group 1 "
                     f"in the best of {len(models)} model(s), need {cfg.min_images_per_group} each", t0, fallback,
                     fallback_points)
    points = best.num_points3D()
    reproj = float(best.compute_mean_reprojection_error())
    if points < cfg.min_points:
        return _fail(f"too few 3D points: {points} < {cfg.min_points}", t0, best_counts, points, reproj)

    shared = sum(1 for point in best.points3D.values()
                 if len({int(group[index_of[e.image_id]]) for e in point.track.elements}) == 2)
    if shared < cfg.min_shared_points or shared < cfg.min_shared_fraction * points:
        return _fail(f"too few 3D points seen by both groups: {shared} of {points} (need {cfg.min_shared_points} and "
                     f"a fraction {cfg.min_shared_fraction:g})", t0, best_counts, points, reproj)

    ids = sorted(best.reg_image_ids())
    idx = np.array([index_of[i] for i in ids])
    centres_A = np.stack([np.asarray(best.images[i].projection_center()).reshape(3) for i in ids])
    fits: dict[int, tuple[Sim3, np.ndarray]] = {}
    for g in (0, 1):
        sel = group[idx] == g
        known = c2w[idx[sel], :3, 3]
        sv = np.linalg.svd(known - known.mean(0), compute_uv=False)
        if not sv[0] > 0 or sv[1] < MIN_CENTRE_SPREAD_RATIO * sv[0]:
            return _fail(f"degenerate camera centres of group {g}: registered ones are (nearly) collinear", t0,
                         best_counts, points, reproj)
        fits[g] = umeyama(centres_A[sel], known)
    T_0_A, res0 = fits[0]
    T_1_A, res1 = fits[1]
    T_0_1 = T_0_A @ T_1_A.inverse()
    rms = float(np.sqrt(np.mean(np.concatenate([res0, T_0_1.s * res1]) ** 2)))
    known0 = c2w[idx[group[idx] == 0], :3, 3]
    spread = float(np.sqrt(((known0 - known0.mean(0)) ** 2).sum(-1).mean()))
    if rms > cfg.max_centre_residual_ratio * spread:
        result = _fail(f"reconstruction disagrees with the known poses: centre residual {rms:.4g} > "
                       f"{cfg.max_centre_residual_ratio:g} × spread {spread:.4g}", t0, best_counts, points, reproj)
        result.centre_residual = rms
        return result
    return SfmResult(T_0_1, "ok", best_counts, int(points), reproj, rms, time.perf_counter() - t0)
