"""Coarse registration of one map pair: extract → match → closed form (in RANSAC or not) → polish."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import torch

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.closed_form import covariance_factors, resolve_axis_labels, solve_sim3
from siren_ns.registration.extract import ExtractConfig, prefilter, select_gaussians
from siren_ns.registration.match import MatchConfig, fpfh_descriptors, match
from siren_ns.registration.polish import PolishConfig, polish_icp
from siren_ns.registration.ransac import RansacConfig, ransac_sim3, support
from siren_ns.registration.similarity import mutual_top_k, normalise_features


class RegistrationError(Exception):
    """Registration cannot give a transform worth trusting; the message says why."""


@dataclass
class CoarseConfig:
    """The coarse stage: semantic correspondences and the closed-form Sim(3)."""

    method: Literal["r", "nr"] = "r"
    """SIREN-R (closed form inside RANSAC) or SIREN-NR (closed form on all correspondences)."""
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    """Which Gaussians take part (filters, text queries or the automatic rule)."""
    match: MatchConfig = field(default_factory=MatchConfig)
    """How partners are drawn in feature space."""
    ransac: RansacConfig = field(default_factory=RansacConfig)
    """SIREN-R's hypothesise-and-verify loop; its inlier threshold and voxel also define the support figures."""
    covariance_weight: float = 0.0
    """λ of the covariance term ‖s R Ȟp − Ȟq‖² in the final closed-form refit (0 = means only); Ȟp's axis
    labels are resolved against the means-only rotation first."""
    polish: PolishConfig = field(default_factory=PolishConfig)
    """Scaled ICP on the Gaussian centres after the coarse solve."""
    min_inlier_fraction: float = 0.1
    """Fewer correspondences agreeing with the result than this fraction: not trusted (do the maps overlap?)."""
    min_coverage_fraction: float = 0.3
    """The agreeing correspondences' target points must occupy at least this fraction of the voxels that all
    matched target points occupy: support from one place (a repeated object) is not trusted."""
    min_coverage: int = 20
    """...and at least this many voxels."""
    seed: int = 0
    """Seed of every random choice (subsets, partner sampling, RANSAC)."""


@dataclass
class RegistrationResult:
    T_target_source: Sim3
    """Maps source model coordinates into the target's."""
    trusted: bool
    """Support is above the thresholds."""
    reason: str
    """Why it is (not) trusted, in words."""
    rule: str
    """The selection rule that chose the Gaussians."""
    counts: dict = field(default_factory=dict)
    support: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)


def register_pair(source: GaussianMap, target: GaussianMap, cfg: CoarseConfig,
                  progress: Callable[[str], None] = lambda stage: None, relevancy=None) -> RegistrationResult:
    """T_target_source for two maps with per-Gaussian features (same encoder), no initial guess."""
    for name, m in (("source", source), ("target", target)):
        if m.features is None:
            raise RegistrationError(f"the {name} map ({m.source}) has no per-Gaussian features")
    if source.features.shape[1] != target.features.shape[1]:
        raise RegistrationError(f"feature widths differ: source {source.features.shape[1]}, target "
                                f"{target.features.shape[1]} (were both maps made with one encoder?)")
    g = torch.Generator().manual_seed(cfg.seed)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    source, target = source.to("cpu"), target.to("cpu")

    progress("extracting feature-rich Gaussians")
    cand_s, cand_t = prefilter(source, cfg.extract, g), prefilter(target, cfg.extract, g)
    counts = {"gaussians": {"source": len(source), "target": len(target)},
              "filtered": {"source": len(cand_s), "target": len(cand_t)}}
    for name, idx in (("source", cand_s), ("target", cand_t)):
        if len(idx) < 3:
            raise RegistrationError(f"only {len(idx)} Gaussians of the {name} map pass the opacity and size filters")
    ext_s, ext_t = source.robust_extent(), target.robust_extent()
    fs, ft = normalise_features(source.features[cand_s], target.features[cand_t])
    if cfg.match.fpfh_weight > 0:
        a = cfg.match.fpfh_weight
        hs = fpfh_descriptors(source.means[cand_s], cfg.match.fpfh_radius * ext_s)
        ht = fpfh_descriptors(target.means[cand_t], cfg.match.fpfh_radius * ext_t)
        fs = torch.nn.functional.normalize(torch.cat((fs, a * hs), -1), dim=-1)
        ft = torch.nn.functional.normalize(torch.cat((ft, a * ht), -1), dim=-1)
    s_to_t, t_to_s = mutual_top_k(fs, ft, cfg.match.candidates)
    rel = None
    if cfg.extract.queries:
        if relevancy is None:
            raise RegistrationError(f"text queries {list(cfg.extract.queries)} need an encoder with a text tower; "
                                    f"these maps' features come from '{source.encoder}'")
        rel = (relevancy(source.features[cand_s].float(), cfg.extract.queries),
               relevancy(target.features[cand_t].float(), cfg.extract.queries))
    sel = select_gaussians(source.means[cand_s], target.means[cand_t], fs, ft, s_to_t, t_to_s, cfg.extract, g, rel)
    counts["selected"] = {"source": int(sel.source.sum()), "target": int(sel.target.sum())}
    for name, n in counts["selected"].items():
        if n < 3:
            raise RegistrationError(f"only {n} Gaussians of the {name} map were selected ({sel.rule})")
    seconds["extract"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    progress("matching features")
    m = match(s_to_t, t_to_s, sel.source, sel.target, cfg.match, g)
    counts["matched_pairs"] = len(m.source)
    if len(m.source) < 3:
        raise RegistrationError(f"only {len(m.source)} correspondences were found")
    si, ti = cand_s[m.source], cand_t[m.target]
    p, q, w = source.means[si].double(), target.means[ti].double(), m.weight.double()
    seconds["match"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    progress("solving the closed-form Sim(3)" + (" in RANSAC" if cfg.method == "r" else ""))
    stats: dict = {}
    if cfg.method == "r":
        rr = ransac_sim3(p, q, w, ext_s, ext_t, cfg.ransac, g)
        inl = rr.inliers
        T = rr.T_target_source
        stats["hypotheses"] = rr.hypotheses
    else:
        s, R, t = solve_sim3(p[None], q[None], w[None])
        T = Sim3(float(s[0]), R[0], t[0])
        inl = (T.apply(p) - q).norm(dim=-1) < cfg.ransac.inlier_threshold * ext_t
    if cfg.covariance_weight > 0 and inl.sum() >= 3:
        Hp = covariance_factors(source.quats[si][inl], source.log_scales[si][inl])[None]
        Hq = covariance_factors(target.quats[ti][inl], target.log_scales[ti][inl])[None]
        Hp = resolve_axis_labels(Hp, Hq, T.R[None])
        s, R, t = solve_sim3(p[inl][None], q[inl][None], w[inl][None], Hp, Hq, cfg.covariance_weight)
        T = Sim3(float(s[0]), R[0], t[0])
    seconds["coarse"] = time.perf_counter() - t2

    if cfg.polish.enabled:
        t3 = time.perf_counter()
        progress("polishing with scaled ICP")
        with_f = cfg.polish.use_features and cfg.match.fpfh_weight == 0
        pr = polish_icp(source.means[cand_s], target.means[cand_t], T, ext_t, cfg.polish,
                        fs if with_f else None, ft if with_f else None)
        T = pr.T_target_source
        stats.update(polish_accepted=pr.accepted, cost_before_polish=pr.score_before,
                     cost_after_polish=pr.score_after)
        seconds["polish"] = time.perf_counter() - t3

    inl, cov, cov_frac = support(T, p, q, cfg.ransac.inlier_threshold * ext_t, cfg.ransac.coverage_voxel * ext_t)
    counts["inlier_pairs"] = int(inl.sum())
    stats.update(inlier_fraction=float(inl.float().mean()), coverage_voxels=cov, coverage_fraction=cov_frac)
    trusted, reason = True, "support above the thresholds"
    if stats["inlier_fraction"] < cfg.min_inlier_fraction:
        trusted = False
        reason = (f"only {stats['inlier_fraction']:.1%} of the correspondences agree with the result (at least "
                  f"{cfg.min_inlier_fraction:.0%} needed): do the maps overlap?")
    elif cov_frac < cfg.min_coverage_fraction or cov < cfg.min_coverage:
        trusted = False
        reason = (f"the agreeing correspondences cover {cov} voxels, {cov_frac:.0%} of those matched (at least "
                  f"{cfg.min_coverage} and {cfg.min_coverage_fraction:.0%} needed): the support is too local to "
                  f"trust (a repeated object?)")
    seconds["total"] = time.perf_counter() - t0
    return RegistrationResult(T, trusted, reason, sel.rule, counts, stats, seconds)
