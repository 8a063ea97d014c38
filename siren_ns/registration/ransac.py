"""SIREN-R: the closed-form Sim(3) inside RANSAC, hypotheses solved in batches.

Scoring counts the *spatial coverage* of a hypothesis' inliers (occupied target voxels), not the inlier pairs:
a repeated object yields a consistent wrong transform supported by many pairs, but all in one place, while
the true transform is supported across the whole overlap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


import torch
from torch import Tensor

from siren_ns.geometry.sim3 import Sim3
from siren_ns.geometry.voxels import voxel_ids
from siren_ns.registration.closed_form import solve_sim3


@dataclass
class RansacConfig:
    """Hypothesise-and-verify settings; distances are fractions of the target map's robust extent."""

    max_hypotheses: int = 20_000
    """Minimal-set hypotheses solved and scored, at most."""
    min_hypotheses: int = 2048
    """...and at least (the adaptive stop below never ends sooner)."""
    confidence: float = 0.999
    """Stop once an all-inlier minimal set would have been drawn with this probability, given the best
    hypothesis' inlier fraction."""
    batch_size: int = 512
    """Hypotheses solved and scored together."""
    inlier_threshold: float = 0.03
    """A pair is an inlier when ‖s R p + t − q‖ is below this (fraction of the target's robust extent).
    Semantic matches are part-accurate, not point-accurate: keep it above the size of an object part."""
    coverage_voxel: float = 0.03
    """Voxel size (fraction of the target's extent) in which inliers' target points are counted once."""
    edge_ratio_tolerance: float = 0.15
    """A sampled triplet is kept only if its three edge-length ratios (target/source) agree within this."""
    min_edge: float = 0.05
    """A sampled triplet's edges must be longer than this (fraction of each map's extent): no degenerate sets."""
    max_score_pairs: int = 20_000
    """Hypotheses are scored on at most this many pairs (a fixed random subset); refits use all of them."""
    refit_top: int = 8
    """The best hypotheses refitted on their inliers before the winner is chosen (local optimisation)."""
    refit_iterations: int = 3
    """Refit rounds: solve on the inliers, recount them."""
    distinct_deg: float = 20.0
    """A hypothesis rotated by more than this from the winner explains the pairs differently: the best-covered
    one is the runner-up, whose coverage says how ambiguous the winner is (a symmetric or repetitive scene)."""


@dataclass
class RansacResult:
    T_target_source: Sim3
    inliers: Tensor
    """[E] bool over all pairs given."""
    coverage: int
    """Occupied target voxels among the inliers."""
    coverage_fraction: float
    """`coverage` over the voxels occupied by all matched target points."""
    hypotheses: int
    """Minimal sets solved."""
    runner_up_coverage: int = 0
    """Coverage (refitted, all pairs) of the best-covered hypothesis rotated by more than `distinct_deg` from
    the winner; 0 when no such hypothesis was drawn."""
    runner_up_angle_deg: float = float("nan")
    """Its rotation away from the winner."""
    runner_up: Sim3 | None = None
    """Its refitted transform (None when `runner_up_coverage` is 0)."""


def _coverage(inl: Tensor, vid: Tensor, n_vox: int) -> Tensor:
    """inl: [B, E] bool, vid: [E] voxel ids -> [B] number of distinct voxels holding an inlier."""
    occ = torch.zeros(inl.shape[0], n_vox, device=inl.device)
    occ.scatter_reduce_(1, vid.expand(inl.shape[0], -1), inl.float(), "amax")
    return occ.sum(1)


def support(T: Sim3, p: Tensor, q: Tensor, threshold: float, voxel: float) -> tuple[Tensor, int, float]:
    """How well pairs agree with T: inlier mask [E], target voxels their inliers occupy, and that count over
    the voxels all matched target points occupy. p, q: [E, 3]"""
    inl = (T.apply(p.double()) - q.double()).norm(dim=-1) < threshold
    vid = voxel_ids(q.double(), voxel, q.new_zeros(3, dtype=torch.float64))
    n_vox = int(vid.max()) + 1
    cov = int(_coverage(inl[None], vid, n_vox)[0])
    return inl, cov, cov / n_vox


def _residuals(s: Tensor, R: Tensor, t: Tensor, p: Tensor, q: Tensor) -> Tensor:
    """s [B], R [B, 3, 3], t [B, 3]; p, q [E, 3] -> [B, E]"""
    return (s[:, None, None] * torch.einsum("bij,ej->bei", R, p) + t[:, None] - q).norm(dim=-1)


def squared_residuals(s: Tensor, R: Tensor, t: Tensor, p: Tensor, q: Tensor) -> Tensor:
    """‖s R p + t − q‖² of every hypothesis at every pair, as one matrix product: s [B], R [B, 3, 3], t [B, 3];
    p, q [E, 3] (centred: the expansion cancels terms of the size of the coordinates) -> [B, E].
    ‖s R p + t − q‖² = s²‖p‖² + ‖t‖² + ‖q‖² + 2s (Rᵀt)·p − 2 t·q − 2s Σ_ij R_ij q_i p_j."""
    E, B = len(p), len(s)
    pairs = torch.cat(((q[:, :, None] * p[:, None, :]).reshape(E, 9), p, q, (p * p).sum(1, keepdim=True),
                       (q * q).sum(1, keepdim=True), p.new_ones(E, 1)), 1)  # [E, 18]
    hyp = torch.cat((-2 * s[:, None] * R.reshape(B, 9), 2 * s[:, None] * torch.einsum("bji,bj->bi", R, t), -2 * t,
                     (s * s)[:, None], s.new_ones(B, 1), (t * t).sum(1, keepdim=True)), 1)  # [B, 18]
    return hyp @ pairs.T


def _sample_triplets(p: Tensor, q: Tensor, w: Tensor, n: int, cfg: RansacConfig, ext_s: float, ext_t: float,
                     g: torch.Generator) -> Tensor:
    """[K, 3] pair indices of triplets that pass the edge-ratio and spread checks (K <= n)."""
    idx = torch.multinomial(w.clamp_min(1e-6), 3 * n, replacement=True, generator=g).view(n, 3)
    P, Q = p[idx], q[idx]
    pairs = ((0, 1), (1, 2), (0, 2))
    lp = torch.stack([(P[:, a] - P[:, b]).norm(dim=-1) for a, b in pairs], -1)
    lq = torch.stack([(Q[:, a] - Q[:, b]).norm(dim=-1) for a, b in pairs], -1)
    ok = (lp.amin(-1) > cfg.min_edge * ext_s) & (lq.amin(-1) > cfg.min_edge * ext_t)
    ratio = lq / lp.clamp_min(1e-12)
    ok &= ratio.amax(-1) <= (1 + cfg.edge_ratio_tolerance) * ratio.amin(-1)
    area = torch.linalg.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], dim=-1).norm(dim=-1)
    ok &= area > 0.1 * lp.amax(-1).pow(2)  # not collinear
    return idx[ok]


def _angles_deg(R0: Tensor, R: Tensor) -> Tensor:
    """Rotation angles between R0 [3, 3] and each of R [B, 3, 3] -> [B] degrees."""
    cos = ((torch.einsum("ij,bij->b", R0.to(R.dtype), R) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def _refit(s, R, t, p, q, w, thr, iterations):
    for _ in range(iterations):
        inl = _residuals(s[None], R[None], t[None], p, q)[0] < thr
        if inl.sum() < 3:
            break
        s2, R2, t2 = (x[0] for x in solve_sim3(p[inl][None], q[inl][None], w[inl][None]))
        if not (torch.isfinite(s2) and s2 > 0):
            break
        s, R, t = s2, R2, t2
    inl = _residuals(s[None], R[None], t[None], p, q)[0] < thr
    return s, R, t, inl


def ransac_sim3(p: Tensor, q: Tensor, w: Tensor, source_extent: float, target_extent: float, cfg: RansacConfig,
                generator: torch.Generator, device: str | torch.device = "cpu") -> RansacResult | None:
    """p, q: [E, 3] matched source and target points, w: [E] weights -> the best-covered Sim(3), or None when
    every minimal set sampled was degenerate (collinear, too short, or solved to a zero scale).

    Minimal sets are drawn on the CPU with `generator`, then solved, scored and refitted on `device`: one seed
    gives the same hypotheses on every device."""
    E = len(p)
    if E < 3:
        raise ValueError(f"RANSAC needs at least 3 correspondences, got {E}")
    dev = torch.device(device)
    # Centred, the coordinates are small enough for float32 scoring however far from its origin a map lies.
    p, q, w = p.detach().cpu().double(), q.detach().cpu().double(), w.detach().cpu().double()
    c_p, c_q = p.mean(0), q.mean(0)
    p64, q64, w64 = (p - c_p).to(dev), (q - c_q).to(dev), w.to(dev)
    p, q, w = p64.float(), q64.float(), w64.float()
    p_cpu, q_cpu, w_cpu = p.cpu(), q.cpu(), w.cpu()  # for drawing minimal sets (the same tensors on the CPU)
    thr = cfg.inlier_threshold * target_extent
    score_idx = torch.randperm(E, generator=generator)[:cfg.max_score_pairs].to(dev)
    ps, qs = p[score_idx], q[score_idx]
    vid_all = voxel_ids(q, cfg.coverage_voxel * target_extent, q.new_zeros(3))
    vid = torch.unique(vid_all[score_idx], return_inverse=True)[1]
    n_vox = int(vid.max()) + 1
    best = []  # (coverage, inlier fraction, s, R, t)
    pool = []  # runner-up candidates: (coverage on the scored pairs, s, R, t)
    solved, attempts, needed = 0, 0, cfg.max_hypotheses
    while solved < min(needed, cfg.max_hypotheses) and attempts < 50:
        attempts += 1
        tri = _sample_triplets(p_cpu, q_cpu, w_cpu, 8 * cfg.batch_size, cfg, source_extent, target_extent, generator)
        tri = tri[: min(cfg.batch_size, cfg.max_hypotheses - solved)].to(dev)
        if len(tri) == 0:
            continue
        s, R, t = solve_sim3(p[tri], q[tri], w[tri])
        solved += len(tri)
        ok = torch.isfinite(s) & (s > 0) & torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1)
        if not ok.any():
            continue
        s, R, t = s[ok], R[ok], t[ok]
        inl = squared_residuals(s, R, t, ps, qs) < thr * thr
        cov = _coverage(inl, vid, n_vox)
        frac = inl.float().mean(1)
        top = torch.topk(cov, min(cfg.refit_top, len(cov))).indices
        best.extend((c, f, s[k], R[k], t[k]) for k, c, f in zip(top, cov[top].tolist(), frac[top].tolist()))
        best = sorted(best, key=lambda x: -x[0])[: cfg.refit_top]
        # Runner-up candidates: the batch's best-covered hypothesis rotated far from the best so far (the best
        # modes outnumber the others, so a plain top-k would hold only the winner's neighbours).
        far_cov = torch.where(_angles_deg(best[0][3], R) > cfg.distinct_deg, cov, torch.full_like(cov, -1))
        k = int(far_cov.argmax())
        if far_cov[k] >= 0:
            pool.append((float(far_cov[k]), s[k], R[k], t[k]))
        eps = max(b[1] for b in best)
        if eps > 0:
            needed = max(cfg.min_hypotheses,
                         int(math.log(1 - cfg.confidence) / math.log(max(1 - eps**3, 1e-12))) + 1)
    if not best:
        return None
    n_vox_all = int(vid_all.max()) + 1
    results = []
    for _, _, s, R, t in best:  # refits in float64: the result is as exact as the data
        s, R, t, inl = _refit(s.double(), R.double(), t.double(), p64, q64, w64, thr, cfg.refit_iterations)
        results.append((int(_coverage(inl[None], vid_all, n_vox_all)[0]), float(w[inl].sum()), s, R, t, inl))
    cov, _, s, R, t, inl = max(results, key=lambda r: (r[0], r[1]))
    s, R, t = float(s), R.cpu(), t.cpu()
    runner_cov, runner_angle, runner = 0, float("nan"), None
    distinct = []
    if pool:
        angles = _angles_deg(R, torch.stack([c[2] for c in pool]).cpu())
        distinct = [c for c, a in zip(pool, angles) if a > cfg.distinct_deg]
    if distinct:
        _, rs, rR, rt = max(distinct, key=lambda c: c[0])
        rs, rR, rt, rinl = _refit(rs.double(), rR.double(), rt.double(), p64, q64, w64, thr, cfg.refit_iterations)
        rs, rR, rt = float(rs), rR.cpu(), rt.cpu()
        runner_angle = float(_angles_deg(R, rR[None])[0])
        if runner_angle > cfg.distinct_deg:  # the refit may fall back into the winner's basin
            runner_cov = int(_coverage(rinl[None], vid_all, n_vox_all)[0])
            runner = Sim3(rs, rR, rt + c_q - rs * rR @ c_p)
    # back from centred coordinates: q = s R (p - c_p) + t + c_q
    T = Sim3(s, R, t + c_q - s * R @ c_p)
    return RansacResult(T, inl.cpu(), cov, cov / n_vox_all, solved, runner_cov, runner_angle, runner)
