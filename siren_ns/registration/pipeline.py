"""Coarse registration of one map pair: correspondences (semantic, geometric or both) → closed form (in RANSAC
or not) → polish → the trust decision, which the routes' results compete under."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Literal

import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.metrics import rotation_error_deg
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.closed_form import covariance_factors, resolve_axis_labels, solve_sim3
from siren_ns.registration.contest import Candidate, ContestConfig, ContestVerdict, decide, same_pose, valid
from siren_ns.registration.extract import ExtractConfig, match_subset, prefilter, select_gaussians
from siren_ns.registration.geometric import GeometricConfig, describe
from siren_ns.registration.half_turns import half_turns
from siren_ns.registration.match import MatchConfig, fpfh_descriptors, match
from siren_ns.registration.polish import PolishConfig, polish_icp
from siren_ns.registration.ransac import RansacConfig, ransac_sim3, support
from siren_ns.registration.similarity import TopK, mutual_top_k, normalise_features
from siren_ns.registration.verify import VerifyConfig, depth_agreement, free_space_violations
from siren_ns.render.view_planning import principal_frame

if TYPE_CHECKING:
    from siren_ns.registration.fine import FineConfig

MIN_GAUSSIANS = 10
"""A map with fewer usable Gaussians than this cannot be registered."""


class RegistrationError(Exception):
    """Registration cannot give a transform worth trusting; the message says why."""


@dataclass
class CoarseConfig:
    """The coarse stage: correspondences, the closed-form Sim(3) and the trust decision."""

    route: Literal["auto", "semantic", "geometric"] = "auto"
    """Where correspondences come from: the maps' semantic features, FPFH descriptors of their geometry, or
    (auto) both routes, each solved and checked, and their pooled correspondences when neither is trusted
    alone; the best trusted result wins."""
    method: Literal["r", "nr"] = "r"
    """SIREN-R (closed form inside RANSAC) or SIREN-NR (closed form on all correspondences)."""
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    """Which Gaussians take part (filters, text queries or the automatic rule)."""
    match: MatchConfig = field(default_factory=MatchConfig)
    """How partners are drawn in feature (or descriptor) space."""
    geometric: GeometricConfig = field(default_factory=GeometricConfig)
    """FPFH descriptors of the geometric route."""
    ransac: RansacConfig = field(default_factory=RansacConfig)
    """SIREN-R's hypothesise-and-verify loop; its inlier threshold and voxel also define the support figures."""
    covariance_weight: float = 0.0
    """λ of the covariance term ‖s R Ȟp − Ȟq‖² in the final closed-form refit of the semantic route (0 = means
    only); Ȟp's axis labels are resolved against the means-only rotation first."""
    polish: PolishConfig = field(default_factory=PolishConfig)
    """Scaled ICP on the Gaussian centres after the coarse solve."""
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    """The check that does not depend on the matches: depth agreement of both maps rendered from shared views."""
    contest: ContestConfig = field(default_factory=ContestConfig)
    """Distinct candidates (the routes' results, competitive runner-ups) decided between by depth agreement."""
    min_inlier_fraction: float = 0.05
    """Fewer correspondences agreeing with the result than this fraction: not trusted (do the maps overlap?).
    FPFH correspondences of a correct result agree 8–12 % of the time on the generated suites."""
    min_coverage_fraction: float = 0.3
    """The agreeing correspondences' target points must occupy at least this fraction of the voxels that all
    matched target points occupy: support from one place (a repeated object) is not trusted."""
    min_coverage: int = 20
    """...and at least this many voxels."""
    confirmed_min_coverage_fraction: float = 0.05
    """Support more local than `min_coverage_fraction` but covering at least this fraction is trusted when the
    fine stage vouches for the result: it confirms it with at least `confirmed_render_agreement` of the
    overlap's pixels agreeing, and every other check passes. Weak lifted features (plain maps from another
    trainer) match all over the map, so their correct results cover little of what was matched: nerfstudio
    splatfacto maps of the fox capture trained on the CPU, RE 0.07°, 13 %; trained on a GPU, 9 %. What the
    coverage bar refuses, a repeated object matched to its twin, the render agreement refuses by itself
    (twins: 0.012 and below)."""
    confirmed_render_agreement: float = 0.12
    """See `confirmed_min_coverage_fraction`. Measured (fine stage's `render_agreement`), poses planned around the
    overlap: correct results on real fox pairs 0.17–0.23; wrong ones 0.012 and below (the fox pair rotated by
    10°: 0.011; twins matched across disjoint crops, hard suite 0.0001–0.003, easy suite 0.0001–0.012); the
    fox map against its mirror image 0.096 (refused by the thickness check anyway). Poses from the training
    cameras' directions (`scripts/calibrate_trust.py --render-pairs`, held-out fox pair and stock splatfacto
    GPU pair): the truth 0.247 and 0.152, rotated by 1–2° 0.107–0.227, by 5° 0.029 and 0.042, by 10° 0.021 and
    0.006, shifted by 2 % of the extent 0.025 and 0.002, by 5 % 0.0002."""
    max_runner_up_ratio: float = 0.4
    """RANSAC's best hypothesis rotated far from the result (`ransac.distinct_deg`), refitted, must cover less
    than this fraction of the voxels the result's refit covers: where another rotation explains the
    correspondences nearly as well (a symmetric or repetitive scene), the two cannot be told apart and neither
    is trusted. Measured: 0 for the semantic route's correct results on baked features (generated easy and
    hard suites, seeds 0–3; both real fox pairs: no distinct hypothesis survives its refit); 0.48–0.65 for
    hard-suite plain pairs whose lifted features gave 180° turns about the floor's normal that passed every
    other check (their runner-ups: other half-turns), 0.82 for a disjoint plain pair's; but also 0.51–0.55 for
    correct results of lifted features on two such pairs, whose own 180° turn is nearly as well supported
    (the geometric route's results, runner-up 0, are trusted there); 0.70–0.94 for the geometric route's
    wrong results on real and hard pairs."""
    seed: int = 0
    """Seed of every random choice (subsets, partner sampling, RANSAC)."""
    device: str = "cpu"
    """Device of the feature similarity pass, RANSAC's scoring and refits, the ICP polish, the support check and
    the depth checks' renders. Minimal sets are drawn on the CPU, so that a seed gives the same hypotheses on
    every device; FPFH (open3d) and the selection's neighbour filters run on the CPU."""


@dataclass
class RouteResult:
    """One route's result and how well it is supported."""

    route: str
    T_target_source: Sim3 | None
    """None when the route gave no transform (too few correspondences, only degenerate hypotheses)."""
    trusted: bool
    reason: str
    counts: dict = field(default_factory=dict)
    support: dict = field(default_factory=dict)
    seconds: float = 0.0
    runner_up: Sim3 | None = None
    """RANSAC's best hypothesis far from the result, when it covers at least `max_runner_up_ratio` of what the
    result covers (unpolished)."""

    def summary(self) -> dict:
        return {"trusted": self.trusted, "reason": self.reason, "counts": self.counts, "support": self.support,
                "seconds": self.seconds,
                "T_target_source": None if self.T_target_source is None else self.T_target_source.to_dict()}


@dataclass
class RegistrationResult:
    T_target_source: Sim3
    """Maps source model coordinates into the target's."""
    trusted: bool
    """Support and depth agreement are above the thresholds."""
    reason: str
    """Why it is (not) trusted, in words."""
    rule: str
    """The selection rule that chose the Gaussians."""
    route: str = "semantic"
    """The route whose result this is."""
    routes: dict = field(default_factory=dict)
    """Every route tried: its RouteResult.summary()."""
    counts: dict = field(default_factory=dict)
    support: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    fine: dict = field(default_factory=dict)
    """The fine stage's account (`FineResult.summary()`, with the coarse transform and verdict), when it ran."""


@dataclass
class _Correspondences:
    p: Tensor
    """[E, 3] float64 source points."""
    q: Tensor
    """[E, 3] float64 target points."""
    w: Tensor
    """[E] weights."""
    counts: dict
    Hp: Tensor | None = None
    """[E, 3, 3] covariance factors (semantic pairs of Gaussians only)."""
    Hq: Tensor | None = None


def unusable_reason(gmap: GaussianMap) -> str | None:
    """Why a map cannot be registered at all (too few finite Gaussians, no spatial extent), or None."""
    n = int(gmap.finite_mask().sum())
    if n < MIN_GAUSSIANS:
        return f"has {n} usable Gaussian{'s' if n != 1 else ''} (at least {MIN_GAUSSIANS} needed)"
    ok = gmap.finite_mask()
    lo, hi = GaussianMap.robust_box(gmap.select(ok))
    if not (hi - lo).norm() > 0:
        return "has all its Gaussians at one point"
    return None


def _top_k(fs: Tensor, ft: Tensor, cfg: CoarseConfig) -> tuple[TopK, TopK]:
    """`mutual_top_k` on `cfg.device`, the candidate lists brought back to the CPU."""
    dev = torch.device(cfg.device)
    lists = mutual_top_k(fs.to(dev), ft.to(dev), cfg.match.candidates, search_dims=cfg.match.search_dims,
                         shortlist=cfg.match.shortlist)
    return tuple(TopK(t.sims.cpu(), t.idx.cpu()) for t in lists)


def _semantic(source, target, cand_s, cand_t, cfg, g, relevancy) -> tuple[_Correspondences, str]:
    """Semantic correspondences between the candidates (`match_subset`'s rows). -> (pairs, rule)"""
    fs, ft = normalise_features(source.features[cand_s], target.features[cand_t])
    if fs.norm(dim=-1).max() < 0.5 or ft.norm(dim=-1).max() < 0.5:
        raise RegistrationError("the maps' features are all identical: they carry nothing to match")
    if cfg.match.fpfh_weight > 0:
        a = cfg.match.fpfh_weight
        hs = fpfh_descriptors(source.means[cand_s], cfg.match.fpfh_radius * source.robust_extent())
        ht = fpfh_descriptors(target.means[cand_t], cfg.match.fpfh_radius * target.robust_extent())
        fs = torch.nn.functional.normalize(torch.cat((fs, a * hs), -1), dim=-1)
        ft = torch.nn.functional.normalize(torch.cat((ft, a * ht), -1), dim=-1)
    s_to_t, t_to_s = _top_k(fs, ft, cfg)
    rel = None
    if cfg.extract.queries:
        if relevancy is None:
            raise RegistrationError(f"text queries {list(cfg.extract.queries)} need an encoder with a text tower; "
                                    f"these maps' features come from '{source.encoder}'")
        rel = (relevancy(source.features[cand_s].float(), cfg.extract.queries),
               relevancy(target.features[cand_t].float(), cfg.extract.queries))
    sel = select_gaussians(source.means[cand_s], target.means[cand_t], fs, ft, s_to_t, t_to_s, cfg.extract, g, rel)
    counts = {"selected": {"source": int(sel.source.sum()), "target": int(sel.target.sum())}}
    m = match(s_to_t, t_to_s, sel.source, sel.target, cfg.match, g)
    counts["matched_pairs"] = len(m.source)
    si, ti = cand_s[m.source], cand_t[m.target]
    pairs = _Correspondences(source.means[si].double(), target.means[ti].double(), m.weight.double(), counts)
    if cfg.covariance_weight > 0:
        pairs.Hp = covariance_factors(source.quats[si], source.log_scales[si])
        pairs.Hq = covariance_factors(target.quats[ti], target.log_scales[ti])
    return pairs, sel.rule


def _geometric(source, target, cand_s, cand_t, cfg, g) -> _Correspondences:
    """FPFH correspondences between the voxel-thinned candidate centres of both maps."""
    gs = describe(source.means[cand_s], source.quats[cand_s], source.log_scales[cand_s], source.robust_extent(),
                  cfg.geometric)
    gt = describe(target.means[cand_t], target.quats[cand_t], target.log_scales[cand_t], target.robust_extent(),
                  cfg.geometric)
    fs, ft = normalise_features(gs.descriptors, gt.descriptors)
    s_to_t, t_to_s = _top_k(fs, ft, cfg)
    no_queries = ExtractConfig(**{**cfg.extract.__dict__, "queries": ()})
    sel = select_gaussians(gs.points, gt.points, fs, ft, s_to_t, t_to_s, no_queries, g)
    m = match(s_to_t, t_to_s, sel.source, sel.target, cfg.match, g)
    counts = {"points": {"source": len(gs.points), "target": len(gt.points)},
              "flat_normals": {"source": gs.flat_normals, "target": gt.flat_normals},
              "selected": {"source": int(sel.source.sum()), "target": int(sel.target.sum())},
              "matched_pairs": len(m.source)}
    return _Correspondences(gs.points[m.source], gt.points[m.target], m.weight.double(), counts)


def _union(a: _Correspondences, b: _Correspondences) -> _Correspondences:
    counts = {"matched_pairs": a.counts["matched_pairs"] + b.counts["matched_pairs"]}
    return _Correspondences(torch.cat((a.p, b.p)), torch.cat((a.q, b.q)), torch.cat((a.w, b.w)), counts)


def _valid(T: Sim3) -> bool:
    return math.isfinite(T.s) and T.s > 0 and bool(torch.isfinite(T.R).all() and torch.isfinite(T.t).all())


def _solve(pairs: _Correspondences, ext_s: float, ext_t: float, cfg: CoarseConfig, g: torch.Generator):
    """-> (T or None, inlier mask [E], stats, competitive runner-up or None)"""
    p, q, w = pairs.p, pairs.q, pairs.w
    stats: dict = {}
    runner_up = None
    if cfg.method == "r":
        rr = ransac_sim3(p, q, w, ext_s, ext_t, cfg.ransac, g, cfg.device)
        if rr is None:
            return None, None, stats, None
        T, inl = rr.T_target_source, rr.inliers
        stats["hypotheses"] = rr.hypotheses
        stats["ransac_coverage"], stats["runner_up_coverage"] = rr.coverage, rr.runner_up_coverage
        stats["runner_up_angle_deg"] = rr.runner_up_angle_deg
        if rr.runner_up is not None and rr.runner_up_coverage >= cfg.max_runner_up_ratio * rr.coverage:
            runner_up = rr.runner_up
    else:
        s, R, t = solve_sim3(p[None], q[None], w[None])
        if not (torch.isfinite(s).all() and s[0] > 0):
            return None, None, stats, None
        T = Sim3(float(s[0]), R[0], t[0])
        inl = (T.apply(p) - q).norm(dim=-1) < cfg.ransac.inlier_threshold * ext_t
    if cfg.covariance_weight > 0 and pairs.Hp is not None and inl.sum() >= 3:
        Hp = resolve_axis_labels(pairs.Hp[inl][None], pairs.Hq[inl][None], T.R[None])
        s, R, t = solve_sim3(p[inl][None], q[inl][None], w[inl][None], Hp, pairs.Hq[inl][None], cfg.covariance_weight)
        if torch.isfinite(s).all() and s[0] > 0:
            T = Sim3(float(s[0]), R[0], t[0])
    return T, inl, stats, runner_up


SUPPORT_OK = "support above the thresholds"


def _support_verdict(stats: dict, cfg: CoarseConfig) -> tuple[bool, str]:
    if stats["inlier_fraction"] < cfg.min_inlier_fraction:
        return False, (f"only {stats['inlier_fraction']:.1%} of the correspondences agree with the result (at least "
                       f"{cfg.min_inlier_fraction:.0%} needed): do the maps overlap?")
    cov, cov_frac = stats["coverage_voxels"], stats["coverage_fraction"]
    if cov_frac < cfg.min_coverage_fraction or cov < cfg.min_coverage:
        return False, (f"the agreeing correspondences cover {cov} voxels, {cov_frac:.0%} of those matched (at least "
                       f"{cfg.min_coverage} and {cfg.min_coverage_fraction:.0%} needed): the support is too local "
                       f"to trust (a repeated object?)")
    runner, won = stats.get("runner_up_coverage", 0), stats.get("ransac_coverage", 0)
    if won and runner >= cfg.max_runner_up_ratio * won:
        return False, (f"a transform rotated {stats['runner_up_angle_deg']:.0f}° from the result is nearly as well "
                       f"supported ({runner} voxels against {won}; at most {cfg.max_runner_up_ratio:.0%} allowed): the "
                       f"scene is symmetric or repetitive and the correspondences cannot tell the two apart")
    return True, SUPPORT_OK


def _depth_verdict(source, target, T, ext_t, inlier_points, cfg: CoarseConfig, stats: dict,
                   seen: dict | None = None, free_space: float = math.nan) -> tuple[bool, str]:
    """seen: `verify.free_space_violations`'s per-registration renders of each map. free_space: T's free-space
    fraction when already measured (it does not depend on the inlier points)."""
    da = depth_agreement(source, target, T, inlier_points, cfg.verify, ext_t, cfg.device)
    stats.update(depth_agreement=da.agreement, depth_pixels=da.pixels, depth_shared_coverage=da.shared_coverage,
                 depth_median_difference=da.median_difference, depth_views=da.views, inlier_thickness=da.thickness)
    if da.thickness < cfg.verify.min_thickness:
        return False, (f"the agreeing correspondences lie on one plane ({da.thickness:.2%} of the extent thick, at "
                       f"least {cfg.verify.min_thickness:.0%} needed): rotations about it and shifts along it are "
                       f"not determined")
    if da.pixels < cfg.verify.min_pixels:
        return False, (f"the two maps draw only {da.pixels} common pixels in {da.views} views of the overlap (at "
                       f"least {cfg.verify.min_pixels} needed): too little overlap to check")
    if da.agreement < cfg.verify.min_agreement:
        return False, (f"rendered from the same {da.views} views of the overlap, only {da.agreement:.0%} of the "
                       f"pixels both maps draw agree in depth (at least {cfg.verify.min_agreement:.0%} needed)")
    fs = free_space if math.isfinite(free_space) else free_space_violations(source, target, T, cfg.verify, ext_t,
                                                                            cfg.device, seen)
    stats.update(free_space_violations=fs)
    if fs > cfg.verify.max_free_space:
        return False, (f"the overlap agrees in depth ({da.agreement:.0%}), but {fs:.0%} of one map's Gaussians stand "
                       f"in space the other saw empty (at most {cfg.verify.max_free_space:.0%} allowed): the map is "
                       f"turned or slid onto the other")
    return True, f"{da.agreement:.0%} of the pixels both maps draw agree in depth"


def _support_stats(pairs: _Correspondences, T: Sim3, ext_t: float, cfg: CoarseConfig, stats: dict) -> Tensor:
    """Support figures of T into `stats`. -> inlier mask [E]"""
    dev = torch.device(cfg.device)
    inl, cov, cov_frac = support(T, pairs.p.to(dev), pairs.q.to(dev), cfg.ransac.inlier_threshold * ext_t,
                                 cfg.ransac.coverage_voxel * ext_t)
    inl = inl.cpu()
    stats.update(inlier_fraction=float(inl.float().mean()), coverage_voxels=cov, coverage_fraction=cov_frac)
    return inl


def _verdict(pairs: _Correspondences, source, target, T: Sim3, cfg: CoarseConfig, stats: dict,
             progress: Callable[[], None], check_support: bool = True, seen: dict | None = None
             ) -> tuple[bool, str, Tensor]:
    """The trust decision on T with a route's correspondences: support (unless `check_support` is off: a
    contest's winner is trusted on depth), then depth agreement; the figures go into `stats`. progress() is
    called before the depth renders. -> (trusted, reason, inlier mask [E])"""
    ext_t = target.robust_extent()
    inl = _support_stats(pairs, T, ext_t, cfg, stats)
    trusted, reason = _support_verdict(stats, cfg) if check_support else (True, "")
    if cfg.verify.enabled and trusted:
        progress()
        trusted, why = _depth_verdict(source, target, T, ext_t, pairs.q[inl], cfg, stats, seen)
        reason = f"{reason} and {why}" if trusted and check_support else why
    return trusted, reason, inl


def _polish(source, target, cand_s, cand_t, T: Sim3, ext_t: float, cfg: CoarseConfig, fs=None, ft=None):
    """`polish_icp` of the candidates' centres on `cfg.device`."""
    dev = torch.device(cfg.device)
    on = lambda x: None if x is None else x.to(dev)  # noqa: E731
    return polish_icp(on(source.means[cand_s]), on(target.means[cand_t]), T, ext_t, cfg.polish, on(fs), on(ft))


def _one_pose(source, cand_s, ext_t: float, cfg: CoarseConfig) -> Callable[[Sim3, Sim3], bool]:
    """`contest.same_pose` judged at the source candidates' centre (where two results must agree)."""
    centre = source.means[cand_s].double().mean(0)
    return lambda A, B: same_pose(A, B, centre, ext_t, cfg.ransac.distinct_deg, cfg.contest)


def _run_route(name, pairs, source, target, cand_s, cand_t, fs, ft, cfg, g, progress, seen=None,
               trusted_before: RouteResult | None = None) -> RouteResult:
    """trusted_before: an earlier route's trusted result; a solve that lands on its pose is neither polished nor
    checked again (it would only repeat that result's checks)."""
    t0 = time.perf_counter()
    ext_s, ext_t = source.robust_extent(), target.robust_extent()
    counts = dict(pairs.counts)
    if len(pairs.p) < 3:
        return RouteResult(name, None, False, f"only {len(pairs.p)} correspondences were found", counts, {},
                           time.perf_counter() - t0)
    progress(f"{name} route: solving the closed-form Sim(3)" + (" in RANSAC" if cfg.method == "r" else ""))
    T, _, stats, runner_up = _solve(pairs, ext_s, ext_t, cfg, g)
    if T is None or not _valid(T):
        return RouteResult(name, None, False, "every hypothesis was degenerate (zero scale or collinear points)",
                           counts, stats, time.perf_counter() - t0)
    if trusted_before is not None and _one_pose(source, cand_s, ext_t, cfg)(T, trusted_before.T_target_source):
        counts["inlier_pairs"] = int(_support_stats(pairs, T, ext_t, cfg, stats).sum())
        return RouteResult(name, T, False, f"the pose of the {trusted_before.route} route's trusted result (not "
                           "polished or checked again)", counts, stats, time.perf_counter() - t0, runner_up)
    if cfg.polish.enabled:
        progress(f"{name} route: polishing with scaled ICP")
        with_f = cfg.polish.use_features and cfg.match.fpfh_weight == 0 and fs is not None
        pr = _polish(source, target, cand_s, cand_t, T, ext_t, cfg, fs if with_f else None, ft if with_f else None)
        if _valid(pr.T_target_source):
            T = pr.T_target_source
        stats.update(polish_accepted=pr.accepted, cost_before_polish=pr.score_before,
                     cost_after_polish=pr.score_after)
    trusted, reason, inl = _verdict(pairs, source, target, T, cfg, stats,
                                    lambda: progress(f"{name} route: rendering both maps to check depth agreement"),
                                    seen=seen)
    counts["inlier_pairs"] = int(inl.sum())
    return RouteResult(name, T, trusted, reason, counts, stats, time.perf_counter() - t0, runner_up)


AGREEMENT_TIE = 0.02
"""Routes whose depth agreements differ by less than this are equally good: the first in route order wins."""


def _best(results: dict[str, RouteResult]) -> RouteResult:
    """Among trusted results, the highest depth agreement (the one figure that does not depend on a route's own
    correspondences), near-ties going to the earlier route (semantic, geometric, union); with none trusted,
    the best-covered result, to report."""
    solved = [r for r in results.values() if r.T_target_source is not None]
    if not solved:
        return next(iter(results.values()))
    trusted = [r for r in solved if r.trusted]
    if not trusted:
        return max(solved, key=lambda r: r.support.get("coverage_fraction", -1.0))
    agreement = lambda r: r.support.get("depth_agreement", 0.0)  # noqa: E731 - absent with the check off
    top = max(agreement(r) for r in trusted)
    return next(r for r in trusted if agreement(r) >= top - AGREEMENT_TIE)


def _half_turns(best: RouteResult, source, target, cand_s, cand_t, cfg: CoarseConfig, progress, seen,
                one_pose: Callable[[Sim3, Sim3], bool]) -> list[Candidate]:
    """The best result's `half_turns`, polished, as unchecked contest candidates. One that is one pose with another
    turn, or that stands in space the other map saw empty, is dropped. One pose with a route's result or
    runner-up is kept: placed by the occupancy of the whole overlap, it is often the closer of the two (hard-plain
    seed 3: the geometric result 5.2° off, the turn of the union's 0.95°)."""
    ext_t = target.robust_extent()
    _, axes, _, _ = principal_frame(target.means[cand_t])
    out, known = [], []
    progress("no result is trusted: placing its half-turns about the target's principal axes")
    for label, T in half_turns(best.T_target_source, axes, source.means[cand_s], target.means[cand_t],
                               cfg.contest.half_turn_voxel * ext_t, cfg.contest.half_turn_placements):
        if cfg.polish.enabled:
            polished = _polish(source, target, cand_s, cand_t, T, ext_t, cfg).T_target_source
            T = polished if _valid(polished) else T
        if any(one_pose(T, A) for A in known):
            continue
        known.append(T)
        free_space = free_space_violations(source, target, T, cfg.verify, ext_t, cfg.device, seen)
        if free_space <= cfg.verify.max_free_space:
            out.append(Candidate(f"{best.route} result {label}", best.route, T, math.nan, 0, math.nan,
                                 free_space=free_space))
    return out


def _better_view(a: Candidate, b: Candidate, cfg: CoarseConfig) -> bool:
    """Whether a's depth check of a pose counts for more than b's: one that can compete (enough pixels, a support
    that is not flat) over one that cannot, then the higher agreement."""
    key = lambda c: (valid(c, cfg.verify.min_thickness, cfg.verify.min_pixels), c.agreement)  # noqa: E731
    return math.isfinite(a.agreement) and key(a) > key(b)


def _contest(best: RouteResult, results: dict[str, RouteResult], sets: dict[str, _Correspondences], source,
             target, cand_s, cand_t, cfg: CoarseConfig, progress, seen=None) -> tuple[RouteResult, bool]:
    """Every route's result and competitive runner-up compete on depth agreement when they are distinct poses
    (`contest.decide`). -> (the result, whether the contest decided its trust)"""
    ext_t = target.robust_extent()
    one_pose = _one_pose(source, cand_s, ext_t, cfg)
    routes = [r for r in results.values() if r.T_target_source is not None]
    poses = [T for r in routes for T in (r.T_target_source, r.runner_up) if T is not None]
    turned = [] if best.trusted or cfg.contest.half_turn_placements <= 0 else _half_turns(
        best, source, target, cand_s, cand_t, cfg, progress, seen, one_pose)
    poses += [c.T_target_source for c in turned]
    if all(one_pose(A, B) for A in poses for B in poses):
        return best, False
    progress("the candidates disagree: rendering each to compare depth agreement")
    cands: list[tuple[Candidate, _Correspondences]] = []
    for r in routes:
        st = r.support
        cands.append((Candidate(r.route, r.route, r.T_target_source, st.get("depth_agreement", math.nan),
                                int(st.get("depth_pixels", 0)), st.get("inlier_thickness", math.nan), r is best,
                                free_space=st.get("free_space_violations", math.nan)), sets[r.route]))
        if r.runner_up is not None:  # polished like the route's result, before poses are compared
            T = r.runner_up if not cfg.polish.enabled else _polish(
                source, target, cand_s, cand_t, r.runner_up, ext_t, cfg).T_target_source
            cands.append((Candidate(f"{r.route} runner-up", r.route, T, math.nan, 0, math.nan), sets[r.route]))
    cands += [(c, sets[best.route]) for c in turned]
    same = [[one_pose(a.T_target_source, b.T_target_source) for b, _ in cands] for a, _ in cands]
    max_fs = cfg.verify.max_free_space
    competes = lambda c: valid(c, cfg.verify.min_thickness, cfg.verify.min_pixels, max_fs)  # noqa: E731
    # No route's correspondences chose a turn, so none is the right place to look at it from: a turn is checked
    # at each route's that agree with it (not the union's: both at once), and keeps its best view. It is checked
    # even when one pose with a checked candidate: one pose spans degrees, and the closest should win.
    views_from = {n: p for n, p in sets.items() if n != "union"} or sets
    checked: dict[int, dict] = {}  # the depth figures of the candidates checked here
    for i, (c, pairs) in enumerate(cands):
        turn = i >= len(cands) - len(turned)
        if not math.isnan(c.agreement):
            continue
        # One competing check per pose is enough: decide() compares poses by their best-drawing candidate.
        twin = next((o for j, (o, _) in enumerate(cands) if j != i and same[i][j] and competes(o)), None)
        if twin is not None and not turn:
            c.same_as = twin.label
            continue
        for name, focus in (views_from.items() if turn else [(c.route, pairs)]):
            st: dict = {}
            inl = _support_stats(focus, c.T_target_source, ext_t, cfg, st)
            _depth_verdict(source, target, c.T_target_source, ext_t, focus.q[inl], cfg, st, seen, c.free_space)
            view = Candidate(c.label, c.route, c.T_target_source, st["depth_agreement"], st["depth_pixels"],
                             st["inlier_thickness"])
            if math.isnan(c.agreement) or _better_view(view, c, cfg):
                c.agreement, c.pixels, c.thickness, c.focus = view.agreement, view.pixels, view.thickness, name
                c.free_space = st.get("free_space_violations", c.free_space)
                checked[i] = {k: v for k, v in st.items() if k.startswith("depth_") or k == "inlier_thickness"}
    # A candidate that would compete on depth must also keep out of the space the other map saw empty.
    for c, _ in cands:
        if math.isnan(c.free_space) and valid(c, cfg.verify.min_thickness, cfg.verify.min_pixels):
            c.free_space = free_space_violations(source, target, c.T_target_source, cfg.verify, ext_t, cfg.device,
                                                 seen)
    def verdict(n: int) -> ContestVerdict:  # among the first n candidates
        if all(same[i][j] for i in range(n) for j in range(n)):
            return ContestVerdict(next(i for i in range(n) if cands[i][0].incumbent), best.trusted, None)
        return decide([c for c, _ in cands[:n]], [row[:n] for row in same[:n]], best.trusted,
                      cfg.verify.min_thickness, cfg.verify.min_pixels, cfg.contest, max_fs)

    v = verdict(len(cands))
    if v.winner < len(cands) - len(turned):  # a half-turn that does not win changes nothing
        v = verdict(len(cands) - len(turned))
    won, pairs = cands[v.winner]
    summary = [{**c.summary(), "competes": competes(c), "free_space_out": c.free_space > max_fs,
                "rotation_from_result_deg": rotation_error_deg(c.T_target_source.R, won.T_target_source.R)}
               for c, _ in cands]
    if v.reason is None:
        best.support["contest"] = summary
        return best, False
    if won.incumbent:
        stats, counts = dict(best.support), best.counts
    else:
        stats = dict(results[won.route].support)
        inl = _support_stats(pairs, won.T_target_source, ext_t, cfg, stats)
        stats.update(checked.get(v.winner, {}))  # a runner-up's, or a route's refused before its depth check
        counts = dict(results[won.route].counts, inlier_pairs=int(inl.sum()))
    # decide() lets no candidate win that stands in space the other map saw empty: its figure was measured above
    stats["contest"], stats["contest_winner"], stats["free_space_violations"] = summary, won.label, won.free_space
    return RouteResult(won.route, won.T_target_source, v.trusted, v.reason, counts, stats, best.seconds), True


def register_pair(source: GaussianMap, target: GaussianMap, cfg: CoarseConfig,
                  progress: Callable[[str], None] = lambda stage: None, relevancy=None,
                  fine: "FineConfig | None" = None, training: tuple = (None, None),
                  seen: dict | None = None) -> RegistrationResult:
    """T_target_source for two maps, no initial guess. The semantic route needs per-Gaussian features of one
    encoder in both maps; `auto` falls back to the geometric route alone when they have none.

    fine: when given, the fine photometric stage refines the winning route's transform, and the trust decision
    is taken again on the refined transform (same support and depth checks), which the fine stage must also
    confirm (its renders agree). training: the (source's, target's) `TrainingCameras` in their maps' frames, or
    None each: the fine stage renders at them (`FineConfig.views_from`). seen: each map's free-space renders
    (`verify.free_space_violations`' dict), filled here; its 'target' entry, kept from a registration against
    the same target map with the same config, is reused (several maps registered to one reference)."""
    for name, m in (("source", source), ("target", target)):
        why = unusable_reason(m)
        if why:
            raise RegistrationError(f"the {name} map ({m.source}) {why}")
    have_features = source.features is not None and target.features is not None
    if cfg.route == "semantic" and not have_features:
        missing = "source" if source.features is None else "target"
        raise RegistrationError(f"the {missing} map has no per-Gaussian features (the semantic route needs them)")
    if have_features and source.features.shape[1] != target.features.shape[1]:
        raise RegistrationError(f"feature widths differ: source {source.features.shape[1]}, target "
                                f"{target.features.shape[1]} (were both maps made with one encoder?)")
    g = torch.Generator().manual_seed(cfg.seed)
    # Each route draws from its own stream: its result does not depend on which routes ran before it.
    streams = {name: torch.Generator().manual_seed(cfg.seed + 7919 * (k + 1))
               for k, name in enumerate(("semantic", "geometric", "union"))}
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    (source, c_s), (target, c_t) = source.to("cpu").centred(), target.to("cpu").centred()
    # Everything below works on the centred maps; transforms are reported between the maps as given.
    to_input = lambda T: Sim3.translation(c_t) @ T @ Sim3.translation(-c_s)  # noqa: E731

    progress("extracting Gaussians")
    cand_s, cand_t = prefilter(source, cfg.extract, g), prefilter(target, cfg.extract, g)
    counts = {"gaussians": {"source": len(source), "target": len(target)},
              "filtered": {"source": len(cand_s), "target": len(cand_t)}}
    for name, idx in (("source", cand_s), ("target", cand_t)):
        if len(idx) < MIN_GAUSSIANS:
            raise RegistrationError(
                f"only {len(idx)} Gaussians of the {name} map pass the opacity (≥ {cfg.extract.min_opacity}) and "
                f"size filters (at least {MIN_GAUSSIANS} needed; is the map trained?)")

    sets: dict[str, _Correspondences] = {}
    seen = {} if seen is None else seen  # each map's free-space renders, for every transform checked below
    fs = ft = None
    geometric_rule = "geometric: FPFH of the voxel-thinned centres, automatic selection"
    rule = geometric_rule
    semantic_error = None
    if cfg.route in ("auto", "semantic") and have_features:
        progress("matching semantic features")
        try:
            gs = streams["semantic"]
            sets["semantic"], rule = _semantic(source, target, match_subset(cand_s, cfg.extract, gs),
                                               match_subset(cand_t, cfg.extract, gs), cfg, gs, relevancy)
            fs, ft = normalise_features(source.features[cand_s], target.features[cand_t])  # the polish's weights
        except RegistrationError as e:
            if cfg.route == "semantic" or cfg.extract.queries:
                raise
            semantic_error = str(e)
    seconds["extract_match"] = time.perf_counter() - t0
    if cfg.route in ("auto", "geometric"):
        t1 = time.perf_counter()
        progress("describing the geometry (FPFH)")
        sets["geometric"] = _geometric(source, target, cand_s, cand_t, cfg, streams["geometric"])
        seconds["geometric_match"] = time.perf_counter() - t1
    results = {}
    for name, pairs in sets.items():
        before = next((r for r in results.values() if r.trusted), None)
        results[name] = _run_route(name, pairs, source, target, cand_s, cand_t, fs, ft, cfg, streams[name],
                                   progress, seen, before)
        seconds[name] = results[name].seconds
    if len(sets) == 2 and not any(r.trusted for r in results.values()):
        # Neither route alone is trusted: pooled, their correspondences may be.
        sets["union"] = _union(sets["semantic"], sets["geometric"])
        results["union"] = _run_route("union", sets["union"], source, target, cand_s, cand_t, fs, ft, cfg,
                                      streams["union"], progress, seen)
        seconds["union"] = results["union"].seconds
    if semantic_error:
        results["semantic"] = RouteResult("semantic", None, False, semantic_error)
    best = _best(results)
    if best.T_target_source is None:
        raise RegistrationError("; ".join(f"{n} route: {r.reason}" for n, r in results.items()))
    by_contest = False
    if cfg.contest.enabled and cfg.verify.enabled:
        t1 = time.perf_counter()
        best, by_contest = _contest(best, results, sets, source, target, cand_s, cand_t, cfg, progress, seen)
        seconds["contest"] = time.perf_counter() - t1
    T, trusted, reason, support = best.T_target_source, best.trusted, best.reason, best.support
    fine_info: dict = {}
    if fine is not None:
        from siren_ns.registration.fine import refine

        t1 = time.perf_counter()
        # The maps were centred: their cameras move with them.
        training = tuple(None if c is None else c.moved(Sim3.translation(-o)) for c, o in zip(training, (c_s, c_t)))
        fr = refine(source, target, T, fine, progress, training)
        fine_info = fr.summary()
        fine_info["T_target_source"] = to_input(fr.T_target_source).to_dict()
        fine_info["T_target_source_coarse"] = to_input(T).to_dict()
        fine_info["coarse_trusted"], fine_info["coarse_reason"] = trusted, reason
        if fr.refined:
            T = fr.T_target_source
            support = dict(support)
            ok, why, _ = _verdict(sets[best.route], source, target, T, cfg, support, lambda: progress(
                "rendering both maps to check depth agreement of the refined transform"), check_support=not by_contest,
                seen=seen)
            if not by_contest:
                trusted, reason = ok, why
            elif trusted:  # the contest's winner, refined, must still pass the depth check
                trusted, reason = ok, f"{best.reason}; refined, {why}" if ok else why
        fine_info["vouched_for_local_support"] = False
        if trusted and not fr.confirmed:
            trusted, reason = False, f"the fine stage cannot confirm it: {fr.reason}"
        elif (not trusted and not by_contest and fr.confirmed and fr.render_agreement >= cfg.confirmed_render_agreement
              and cfg.confirmed_min_coverage_fraction < cfg.min_coverage_fraction):
            local, support = replace(cfg, min_coverage_fraction=cfg.confirmed_min_coverage_fraction), dict(support)
            ok, why, _ = _verdict(sets[best.route], source, target, T, local, support, lambda: progress(
                "the fine stage confirms a result with local support: checking its depth agreement"), seen=seen)
            if ok:
                trusted, fine_info["vouched_for_local_support"] = True, True
                reason = (
                    f"{support['coverage_fraction']:.0%} of the matched voxels covered (under "
                    f"{cfg.min_coverage_fraction:.0%}), but the fine stage confirms it ({fr.render_agreement:.0%} of "
                    f"the overlap's pixels agree, at least {cfg.confirmed_render_agreement:.0%} needed); "
                    + why.removeprefix(f"{SUPPORT_OK} and "))
        seconds["fine"] = time.perf_counter() - t1
    seconds["total"] = time.perf_counter() - t0
    counts.update(best.counts)
    reason = reason if len(results) == 1 else f"{best.route} route: {reason}"
    if best.route == "union":
        rule = f"{rule}; and {geometric_rule}"
    elif best.route == "geometric":
        rule = geometric_rule
    routes = {n: r.summary() for n, r in results.items()}
    for n, r in results.items():
        if r.T_target_source is not None:
            routes[n]["T_target_source"] = to_input(r.T_target_source).to_dict()
    return RegistrationResult(to_input(T), trusted, reason, rule, best.route, routes, counts, support, seconds,
                              fine_info)
