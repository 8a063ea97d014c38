"""Classical Open3D registration baselines on Gaussian centres and colours.

Every method registers the source cloud into the target cloud and returns a `Sim3` T_target_source in
the *original* frames of the two maps. Open3D's features and thresholds are absolute lengths, so all
methods run on normalised clouds: each cloud is centred at the centre of its robust box and divided
by its robust extent (the diagonal of the per-axis [p, 100 - p] percentile box, the definition of
`GaussianMap.robust_box` / `robust_extent`). All lengths in `BaselineConfig` are fractions of that
normalised extent (which is 1). A result T_norm found between the normalised clouds maps back as

    T_target_source = N_tgt⁻¹ ∘ T_norm ∘ N_src,   N(x) = (x − c) / e.

Rigid methods can only be right when the two extents relate by the true scale. Handed the true scale
s (`true_scale`), the methods also run with the source normalised by e_tgt / s instead of its own
extent: then N_tgt ∘ T_true ∘ N_src⁻¹ has scale s · (e_tgt / s) / e_tgt = 1, i.e. it is rigid and a
rigid method can represent it exactly (their best case). Those results carry the suffix "+true-scale".

open3d is imported inside the functions: it is heavy and only the benchmarks need it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from siren_ns.gaussians import robust_box
from siren_ns.geometry.sim3 import Sim3

RANSAC_FPFH = "open3d-ransac-fpfh"
FGR = "open3d-fgr"
ICP_POINT_TO_PLANE = "open3d-icp-point-to-plane"
COLORED_ICP = "open3d-colored-icp"
CLASSICAL_PIPELINE = "open3d-classical-pipeline"
ALL_METHODS: tuple[str, ...] = (RANSAC_FPFH, FGR, ICP_POINT_TO_PLANE, COLORED_ICP, CLASSICAL_PIPELINE)
TRUE_SCALE_SUFFIX = "+true-scale"


@dataclass(frozen=True)
class BaselineConfig:
    """Parameters of the Open3D baselines. Lengths are fractions of the normalised robust extent (= 1)."""

    percentile: float = 2.0
    """Percentile of the robust box used for normalisation (as `GaussianMap.robust_box`)."""
    voxel_size: float = 0.01
    """Voxel size of the downsampled clouds used for FPFH and the global methods (RANSAC, FGR)."""
    normal_radius: float = 0.03
    """Search radius of the normal estimation on the global-registration clouds (3 voxels)."""
    normal_max_nn: int = 30
    """Maximum neighbours of the normal estimation."""
    fpfh_radius: float = 0.10
    """Search radius of the FPFH features (10 voxels: on the synthetic crops it beat Open3D's tutorial
    ratio of 5 voxels, which sees little more than a plane on floor-dominated scenes)."""
    fpfh_max_nn: int = 100
    """Maximum neighbours of the FPFH features."""
    ransac_max_correspondence: float = 0.015
    """Inlier distance of RANSAC and of its distance checker (1.5 voxels)."""
    ransac_mutual_filter: bool = False
    """Keep only mutual nearest-neighbour feature matches. Off: on the synthetic crops it was no more
    accurate and 4x slower (Open3D falls back to all matches when too few mutual ones remain)."""
    ransac_edge_length: float = 0.9
    """Edge-length similarity threshold of the RANSAC correspondence checker."""
    ransac_max_iteration: int = 100_000
    """RANSAC iterations (Open3D's default)."""
    ransac_confidence: float = 0.999
    """RANSAC early-stop confidence (Open3D's default)."""
    fgr_max_correspondence: float = 0.005
    """FGR's maximum correspondence distance (0.5 voxels, Open3D's tutorial ratio)."""
    fgr_iterations: int = 64
    """FGR iterations (Open3D's default)."""
    icp_voxel_size: float = 0.005
    """Voxel size of the clouds used by the ICP stages (finer than the feature clouds)."""
    icp_normal_radius: float = 0.015
    """Normal-estimation radius on the ICP clouds (3 ICP voxels)."""
    icp_schedule: tuple[float, ...] = (0.08, 0.04, 0.02, 0.01)
    """Coarse-to-fine maximum correspondence distances of the ICPs started from identity
    (point-to-plane and colored ICP): a generous first stage gives them their best basin."""
    refine_max_correspondence: float = 0.01
    """Point-to-plane refinement distance after RANSAC in the classical pipeline (1 voxel)."""
    scale_max_correspondence: float = 0.005
    """Point-to-point ICP-with-scaling distance, the last stage of the classical pipeline."""
    icp_max_iteration: int = 50
    """Iterations per ICP stage."""
    colored_lambda_geometric: float = 0.968
    """Weight of the geometric term in colored ICP (Open3D's default)."""


@dataclass
class BaselineResult:
    """One method's answer. On failure `error` says why and T_target_source is the identity."""

    name: str
    """Method name, e.g. "open3d-ransac-fpfh"; handed the true scale: "open3d-ransac-fpfh+true-scale"."""
    T_target_source: Sim3
    """Source-to-target transform in the original frames of the two inputs."""
    seconds: float
    """Wall time of the method, normalisation and its own preprocessing (downsampling, normals, FPFH) included."""
    error: str | None = None
    """Set when the method raised or found no correspondence."""
    fitness: float | None = None
    """Open3D's fitness (inlier fraction) of the last stage, in the normalised frames."""
    inlier_rmse: float | None = None
    """Open3D's inlier RMSE of the last stage, in normalised units (fraction of the target's extent)."""
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# Normalisation


def normalising_transform(points, percentile: float = 2.0, extent: float | None = None) -> Sim3:
    """N(x) = (x − c) / e with c the centre of the robust box and e its diagonal (or `extent` if given)."""
    lo, hi = robust_box(points, percentile)
    e = float((hi - lo).norm()) if extent is None else float(extent)
    if not (np.isfinite(e) and e > 0):
        raise ValueError(f"degenerate cloud: robust extent {e}")
    c = (lo + hi) / 2
    return Sim3(1.0 / e, torch.eye(3, dtype=torch.float64), -c / e)


def to_original_frames(T_norm: np.ndarray | Tensor, N_src: Sim3, N_tgt: Sim3) -> Sim3:
    """T_target_source = N_tgt⁻¹ ∘ T_norm ∘ N_src, T_norm a 4x4 [[sR, t], [0, 1]] between normalised clouds."""
    T = Sim3.from_matrix(torch.tensor(np.array(T_norm, dtype=np.float64)))
    # Open3D's rotations are orthonormal to ~1e-15; re-project so Sim3.R is a rotation exactly.
    U, _, Vt = torch.linalg.svd(T.R)
    R = U @ torch.diag(torch.tensor([1.0, 1.0, torch.linalg.det(U @ Vt).sign().item()], dtype=torch.float64)) @ Vt
    return N_tgt.inverse() @ Sim3(T.s, R, T.t) @ N_src


# ---------------------------------------------------------------------------------------------
# Open3D helpers


def _as_numpy(x, name: str) -> np.ndarray:
    a = x.detach().to(torch.float64).cpu().numpy() if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape [N, 3], got {a.shape}")
    return a


class _Cloud:
    """A normalised cloud and its lazily built Open3D versions (downsampled, normals, FPFH)."""

    def __init__(self, xyz: np.ndarray, rgb: np.ndarray, cfg: BaselineConfig):
        self.xyz, self.rgb, self.cfg = xyz, rgb, cfg
        self._cache: dict = {}

    def _pcd(self):
        import open3d as o3d

        p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz))
        p.colors = o3d.utility.Vector3dVector(np.clip(self.rgb, 0.0, 1.0))
        return p

    def _down(self, voxel: float, normal_radius: float):
        import open3d as o3d

        key = ("down", voxel, normal_radius)
        if key not in self._cache:
            p = self._pcd().voxel_down_sample(voxel)
            p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=self.cfg.normal_max_nn))
            self._cache[key] = p
        return self._cache[key]

    def feature_cloud(self):
        return self._down(self.cfg.voxel_size, self.cfg.normal_radius)

    def icp_cloud(self):
        return self._down(self.cfg.icp_voxel_size, self.cfg.icp_normal_radius)

    def fpfh(self):
        import open3d as o3d

        if "fpfh" not in self._cache:
            self._cache["fpfh"] = o3d.pipelines.registration.compute_fpfh_feature(
                self.feature_cloud(),
                o3d.geometry.KDTreeSearchParamHybrid(radius=self.cfg.fpfh_radius, max_nn=self.cfg.fpfh_max_nn),
            )
        return self._cache["fpfh"]


def _check(result, what: str):
    if len(result.correspondence_set) == 0 or result.fitness == 0:
        raise RuntimeError(f"{what} found no correspondences")
    return result


def _ransac(src: _Cloud, tgt: _Cloud, cfg: BaselineConfig, seed: int):
    import open3d as o3d

    reg = o3d.pipelines.registration
    d = cfg.ransac_max_correspondence
    o3d.utility.random.seed(seed)
    res = reg.registration_ransac_based_on_feature_matching(
        src.feature_cloud(),
        tgt.feature_cloud(),
        src.fpfh(),
        tgt.fpfh(),
        cfg.ransac_mutual_filter,
        d,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.ransac_edge_length), reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(cfg.ransac_max_iteration, cfg.ransac_confidence),
    )
    return _check(res, "RANSAC")


def _icp(src_pcd, tgt_pcd, dist: float, init: np.ndarray, estimation, cfg: BaselineConfig, colored: bool = False):
    import open3d as o3d

    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=cfg.icp_max_iteration)
    fn = reg.registration_colored_icp if colored else reg.registration_icp
    return _check(fn(src_pcd, tgt_pcd, dist, init, estimation, crit), "ICP")


# ---------------------------------------------------------------------------------------------
# Methods: (source, target, cfg, seed) -> Open3D RegistrationResult between the normalised clouds


def method_ransac_fpfh(src: _Cloud, tgt: _Cloud, cfg: BaselineConfig, seed: int):
    """Global registration: RANSAC over FPFH feature matches (rigid)."""
    return _ransac(src, tgt, cfg, seed)


def method_fgr(src: _Cloud, tgt: _Cloud, cfg: BaselineConfig, seed: int):
    """Fast Global Registration on FPFH feature matches (rigid)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)  # FGR samples tuples at random
    opt = reg.FastGlobalRegistrationOption(
        maximum_correspondence_distance=cfg.fgr_max_correspondence, iteration_number=cfg.fgr_iterations
    )
    res = reg.registration_fgr_based_on_feature_matching(src.feature_cloud(), tgt.feature_cloud(), src.fpfh(), tgt.fpfh(), opt)
    return _check(res, "FGR")


def method_icp_point_to_plane(src: _Cloud, tgt: _Cloud, cfg: BaselineConfig, seed: int):
    """Point-to-plane ICP from identity (between the normalised clouds), coarse to fine (rigid)."""
    import open3d as o3d

    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    T, res = np.eye(4), None
    for d in cfg.icp_schedule:
        res = _icp(src.icp_cloud(), tgt.icp_cloud(), d, T, est, cfg)
        T = res.transformation
    return res


def method_colored_icp(src: _Cloud, tgt: _Cloud, cfg: BaselineConfig, seed: int):
    """Colored ICP (Park et al. 2017) from identity, coarse to fine (rigid)."""
    import open3d as o3d

    est = o3d.pipelines.registration.TransformationEstimationForColoredICP(lambda_geometric=cfg.colored_lambda_geometric)
    T, res = np.eye(4), None
    for d in cfg.icp_schedule:
        res = _icp(src.icp_cloud(), tgt.icp_cloud(), d, T, est, cfg, colored=True)
        T = res.transformation
    return res


def method_classical_pipeline(src: _Cloud, tgt: _Cloud, cfg: BaselineConfig, seed: int):
    """What a strong user assembles: RANSAC+FPFH, then point-to-plane ICP, then point-to-point ICP with
    scaling (the only stage that can correct the scale left by the per-cloud normalisation)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    res = _ransac(src, tgt, cfg, seed)
    res = _icp(src.icp_cloud(), tgt.icp_cloud(), cfg.refine_max_correspondence, res.transformation,
               reg.TransformationEstimationPointToPlane(), cfg)
    res = _icp(src.icp_cloud(), tgt.icp_cloud(), cfg.scale_max_correspondence, res.transformation,
               reg.TransformationEstimationPointToPoint(with_scaling=True), cfg)
    return res


METHODS: dict[str, Callable] = {
    RANSAC_FPFH: method_ransac_fpfh,
    FGR: method_fgr,
    ICP_POINT_TO_PLANE: method_icp_point_to_plane,
    COLORED_ICP: method_colored_icp,
    CLASSICAL_PIPELINE: method_classical_pipeline,
}


# ---------------------------------------------------------------------------------------------


def _run_one(name: str, label: str, src_xyz, src_rgb, tgt_xyz, tgt_rgb, src_extent, cfg, seed) -> BaselineResult:
    t0 = time.perf_counter()
    try:
        N_src = normalising_transform(src_xyz, cfg.percentile, src_extent)
        N_tgt = normalising_transform(tgt_xyz, cfg.percentile)
        src = _Cloud(N_src.apply(torch.from_numpy(src_xyz)).numpy(), src_rgb, cfg)
        tgt = _Cloud(N_tgt.apply(torch.from_numpy(tgt_xyz)).numpy(), tgt_rgb, cfg)
        res = METHODS[name](src, tgt, cfg, seed)
        T = to_original_frames(res.transformation, N_src, N_tgt)
        return BaselineResult(label, T, time.perf_counter() - t0, None, float(res.fitness), float(res.inlier_rmse),
                              {"n_correspondences": len(res.correspondence_set)})
    except Exception as exc:  # noqa: BLE001 - a benchmark records every failure and goes on
        return BaselineResult(label, Sim3.identity(), time.perf_counter() - t0, f"{type(exc).__name__}: {exc}")


def run_open3d_baselines(
    src_xyz,
    src_rgb,
    tgt_xyz,
    tgt_rgb,
    *,
    seed: int = 0,
    true_scale: float | None = None,
    methods: Sequence[str] = ALL_METHODS,
    cfg: BaselineConfig = BaselineConfig(),
) -> list[BaselineResult]:
    """Run the Open3D baselines, source into target.

    src_xyz, tgt_xyz: [N, 3] positions (torch or numpy), each in its own map's frame; src_rgb, tgt_rgb:
    [N, 3] colours in [0, 1]. Rows with a non-finite position or colour are dropped. `seed` seeds
    Open3D's random generator before every randomised stage, so results are reproducible.
    With `true_scale` (the scale of the true T_target_source) each method runs a second time with
    the source normalised by ext_tgt / true_scale, named with the suffix "+true-scale".
    -> one `BaselineResult` per method (then per method "+true-scale"), in the order of `methods`.
    Method failures are recorded in `error`, never raised; malformed inputs raise ValueError.
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {list(METHODS)}")
    if true_scale is not None and not (np.isfinite(true_scale) and true_scale > 0):
        raise ValueError(f"true_scale must be finite and positive, got {true_scale}")
    clouds = []
    for xyz, rgb, name in ((src_xyz, src_rgb, "src"), (tgt_xyz, tgt_rgb, "tgt")):
        xyz, rgb = _as_numpy(xyz, f"{name}_xyz"), _as_numpy(rgb, f"{name}_rgb")
        if len(xyz) != len(rgb):
            raise ValueError(f"{name}_xyz and {name}_rgb differ in length: {len(xyz)} vs {len(rgb)}")
        ok = np.isfinite(xyz).all(1) & np.isfinite(rgb).all(1)
        clouds.append((np.ascontiguousarray(xyz[ok]), np.ascontiguousarray(rgb[ok])))
    (sx, sc), (tx, tc) = clouds

    results = [_run_one(m, m, sx, sc, tx, tc, None, cfg, seed) for m in methods]
    if true_scale is not None:
        try:
            lo, hi = robust_box(tx, cfg.percentile)
            src_extent = float((hi - lo).norm()) / true_scale
        except Exception:  # noqa: BLE001 - the per-method runs record the failure
            src_extent = float("nan")
        results += [_run_one(m, m + TRUE_SCALE_SUFFIX, sx, sc, tx, tc, src_extent, cfg, seed) for m in methods]
    return results
