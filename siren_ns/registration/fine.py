"""Fine photometric registration (SIREN §4): both maps rendered at the same poses around their overlap,
correspondences between the two renders of each pose, and the residual Sim(3) solved from them.

The source is rendered moved by the current estimate T, so a perfect T makes both renders of a pose alike and
every correspondence sits at one pixel; what is left is the residual D (moved source → target), and T ← D ∘ T.
Correspondences come from dense optical flow (default), SIFT or XFeat + LighterGlue (`local_features`). Solvers of D:
- "depth" (default): each correspondence lifted to 3D in both maps by their depth renders, RANSAC's closed form
  on those pairs, then the symmetric reprojection error minimised (a point's depth error hardly moves its
  reprojection into the pose it was matched in, so this pins the rotation down far better than 3D distances);
- "photometric": direct alignment, Gauss–Newton on the colour difference of the renders (no correspondences);
- "sfm": the paper's route, structure from motion through pycolmap on all the renders (`sfm_align`), then the
  Sim(3) between the reconstructed camera centres of each map's renders.
The poses stay fixed in the target frame over the rounds, so the costs are comparable between rounds. Never
worse: a refinement replaces the coarse transform only if it lowers the photometric cost (the colour difference
where both maps draw) and does not raise the geometric one (what the coarse stage's ICP lowered); a refined
transform is then polished by ICP. A round whose estimate raises the geometric cost is polished first and judged
there when that lands clearly lower than the coarse result: the renders can move a coarse result out of a shallow
basin of that cost into a deeper one. The renders' agreement at the result (`render_agreement`) is the evidence
the trust decision takes from this stage.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
import torch
from torch import Tensor

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.axis_angle import axis_angle_to_rotmat, skew
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.local_features import (LocalFeatureConfig, extract, flow_matches, match_keypoints,
                                                   mutual_ratio_matches)
from siren_ns.registration.polish import PolishConfig, polish_icp
from siren_ns.registration.ransac import RansacConfig, ransac_sim3
from siren_ns.registration.verify import box_views, crop_to_box, fill_distance, in_box, overlap_box
from siren_ns.render import PinholeCameras, render_map
from siren_ns.render.cameras import intrinsics, look_at
from siren_ns.render.view_planning import spread_cameras
from siren_ns.render.visibility import seen_fraction
from siren_ns.render.views_in_parallel import map_views


@dataclass
class FineConfig:
    """The fine photometric stage: rendered views of the overlap, local features, the residual Sim(3)."""

    views: int = 12
    """Poses around the overlap at which both maps are rendered."""
    views_from: Literal["auto", "plan", "cameras"] = "auto"
    """Where the poses are: "plan", on rings around the overlap's box (`box_views`); "cameras", in the directions
    of the training cameras of both maps (the source's moved by the estimate) that see the overlap, `views` of
    them spread over the capture (`camera_views`); "auto", "cameras" where the maps bring at least
    `min_camera_views` such cameras, else "plan". A map seen from where it was not captured (behind a wall, under
    a table) shows what no photo constrained, and the two maps disagree there even when aligned."""
    min_camera_views: int = 4
    """"auto" views: fewer training cameras than this seeing the overlap, and the poses are planned."""
    min_view_overlap: float = 0.5
    """A training camera sees the overlap when at least this fraction of the overlap's Gaussians project into its
    image, in front of it."""
    distances: tuple[float, ...] = (1.0, 0.6)
    """Camera distances, alternating, as multiples of the distance at which the overlap's box fills the view."""
    width: int = 320
    """Width of the renders in pixels."""
    height: int = 240
    """Height of the renders in pixels."""
    fov_x_deg: float = 60.0
    """Horizontal field of view of the renders."""
    overlap_radius: float = 0.02
    """The overlap: target Gaussians with a moved source Gaussian within this fraction of the target's extent."""
    enlarge: float = 1.25
    """The overlap's box is enlarged by this factor; both maps are cropped to it before rendering (content
    outside the overlap would hide it from some poses)."""
    min_opacity: float = 0.3
    """Only Gaussians at least this opaque are rendered."""
    min_drawn: float = 0.1
    """A pose is kept only if each map draws at least this fraction of its pixels."""
    min_similarity: float = 0.5
    """A pose is kept only if the two renders' pooled embeddings (the mean of the map encoder's dense features
    over the pixels both draw) have at least this cosine."""
    features: LocalFeatureConfig = field(default_factory=LocalFeatureConfig)
    """Local features of the renders."""
    solver: Literal["depth", "photometric", "sfm"] = "depth"
    """How the residual Sim(3) is solved from the matches (see the module's docstring)."""
    min_alpha: float = 0.5
    """A keypoint is lifted to 3D only where its render is at least this opaque (its depth is a surface's)."""
    max_depth_step: float = 0.05
    """...and where the depth varies by less than this fraction of itself over the 3x3 pixels around it."""
    inlier_threshold: float = 0.01
    """RANSAC's threshold on the lifted matches' 3D distance ("depth" solver), as a fraction of the target's
    extent; it only seeds the reprojection refinement."""
    reprojection_threshold: float = 2.0
    """A match agrees with a residual when both its reprojection errors are below this many pixels; also the
    scale of the refinement's Huber loss ("depth" solver)."""
    min_inliers: int = 30
    """Fewer agreeing matches than this: the round gives no update."""
    min_inlier_fraction: float = 0.25
    """...or fewer than this fraction of the lifted matches."""
    max_update_deg: float = 20.0
    """A residual rotating by more than this is not a refinement: the round gives no update."""
    max_update_translation: float = 0.2
    """...nor one moving the overlap's centre by more than this fraction of the target's extent."""
    blur_pixels: tuple[float, ...] = (2.0, 2.0, 1.0, 1.0, 0.5, 0.5)
    """"photometric" solver: the renders are blurred by this many pixels in round 1, 2, ... (the last value
    for later rounds): a wide basin first, then precision."""
    geometric_distance: float = 0.01
    """Scale of the geometric cost (`polish.alignment_cost`: truncated squared distances of the overlap's source
    centres to the nearest target centre), as a fraction of the target's extent."""
    min_render_agreement: float = 0.025
    """The fine stage confirms a result only if at least this fraction of the overlap's pixels agree
    (`render_agreement`). Measured: correct results on the real fox pairs 0.17–0.19 (0.17–0.23 after
    refinement), on the generated hard suite 0.04–0.10 (geometric route, hard-4 and hard-plain-4: 0.04); the
    fox pair rotated by 10° 0.011, shifted by 5 % of its extent 0.000."""
    geometric_tolerance: float = 0.002
    """A refinement may raise the geometric cost by this fraction of itself (and must lower the photometric one).
    Two separately trained maps' centres never coincide, so that cost is flat near the truth: on the stock
    splatfacto fox pair a round that took the rotation error from 0.56° to 0.24° raised it by 0.04 %."""
    min_photometric_gain: float = 0.005
    """A refinement that lowers the photometric cost by less than this fraction of the coarse transform's must
    lower the geometric cost too (`geometric_tolerance` is for clear photometric gains): where both costs are
    flat the renders' own bias decides, and the coarse stage's ICP on the centres is the more precise.
    Measured (2026-12-23): on a GPU-trained fox pair a round that took the coarse 0.086° to 0.224° lowered
    the photometric cost by 0.09 % and raised the geometric one by 0.18 %; real refinements of the held-out
    fox pair (SIREN-NR's 0.94°, starts 1–10° or 2 % off: to 0.08–0.46°) lowered them by 1.9–22.5 % and
    5.8–70 %; on hard-plain seed 6 (0.905° → 0.275°) by 0.34 % and 0.77 %."""
    polish: PolishConfig = field(default_factory=PolishConfig)
    """Scaled ICP on the Gaussian centres, started from a refined transform."""
    rounds: int = 2
    """Solve–re-render rounds at most."""
    tolerance_deg: float = 0.005
    """Stop when a residual rotates by less than this..."""
    tolerance_translation: float = 0.0002
    """...and moves the overlap's centre by less than this fraction of the target's extent."""
    seed: int = 0
    """Seed of RANSAC's sampling."""
    device: str = "cpu"
    """Where the renders run (cpu, cuda: gsplat); the rest of the stage runs on the CPU."""


@dataclass
class FineResult:
    T_target_source: Sim3
    """The refined transform, or the coarse one when no refinement lowered the alignment cost."""
    refined: bool
    """Whether the result differs from the coarse transform."""
    confirmed: bool
    """Whether the renders agree with the result: a round found a residual within the update bounds that enough
    correspondences agree with, and `render_agreement` is at least `min_render_agreement`."""
    reason: str
    """What happened, in words."""
    views: dict
    """Poses planned and kept, and why the others were dropped."""
    rounds: list[dict]
    """Per round: the cost of the estimate rendered, keypoints, matches, lifted matches, inliers, the residual."""
    cost_before: float
    """Photometric cost of the coarse transform: mean absolute colour difference where both maps draw."""
    cost_after: float
    """...of the result."""
    seconds: dict
    render_agreement: float = float("nan")
    """`render_agreement` of the result: the fraction of the overlap's pixels where both renders show the same
    content at the same place (optical flow under 2 pixels)."""

    def summary(self) -> dict:
        return {"refined": self.refined, "confirmed": self.confirmed, "reason": self.reason,
                "render_agreement": self.render_agreement, "cost_before": self.cost_before,
                "cost_after": self.cost_after, "views": self.views, "rounds": self.rounds, "seconds": self.seconds,
                "T_target_source": self.T_target_source.to_dict()}


@dataclass
class _Renders:
    rgb: Tensor
    depth: Tensor
    alpha: Tensor


def _subset(r, idx: list[int]) -> _Renders:
    return _Renders(r.rgb[idx], r.depth[idx], r.alpha[idx])


def overlap_points(source: GaussianMap, target: GaussianMap, T: Sim3, radius: float, min_opacity: float) -> Tensor:
    """Centres [P, 3] of the opaque target Gaussians that have an opaque moved source Gaussian within `radius`."""
    from scipy.spatial import cKDTree

    tgt = target.means[target.opacities >= min_opacity].double()
    src = T.apply(source.means[source.opacities >= min_opacity].double())
    if len(tgt) == 0 or len(src) == 0:
        return tgt[:0]
    d, _ = cKDTree(src.cpu().numpy()).query(tgt.cpu().numpy(), k=1, distance_upper_bound=radius)
    return tgt[torch.from_numpy(np.isfinite(d))]


def render_agreement(t_render, s_render, views: list[int], cfg: LocalFeatureConfig, max_flow: float = 2.0) -> float:
    """Fraction of the grid points where both renders are opaque whose forward–backward-consistent optical flow
    (target render → source render) is shorter than `max_flow` pixels: how much of the overlap the two maps
    show at the same place, seen by image content rather than by depth (nan when nothing is drawn by both)."""
    both = (t_render.alpha[..., 0] > 0.5) & (s_render.alpha[..., 0] > 0.5)
    n = agree = 0
    step = cfg.grid_step
    for c in views:
        n += int(both[c][step // 2::step, step // 2::step].sum())
        xy_t, xy_s = flow_matches(t_render.rgb[c], s_render.rgb[c], both[c], cfg)
        agree += int((np.linalg.norm(xy_s - xy_t, axis=1) < max_flow).sum())
    return agree / n if n else float("nan")


def photometric_cost(a, b) -> tuple[float, int]:
    """Mean absolute colour difference of two renders of the same poses where both draw (alpha > 0.5).
    a, b: RenderOutput [C, H, W, ·] -> (cost, pixels)."""
    both = (a.alpha[..., 0] > 0.5) & (b.alpha[..., 0] > 0.5)
    n = int(both.sum())
    if n == 0:
        return float("inf"), 0
    return float((a.rgb - b.rgb).abs().mean(-1)[both].mean()), n


def lift_keypoints(xy: np.ndarray, depth: Tensor, alpha: Tensor, c2w: Tensor, K: Tensor, min_alpha: float,
                   max_step: float) -> tuple[Tensor, Tensor]:
    """World points of keypoints from a depth render.

    xy: [M, 2] pixels (top-left centre at 0.5); depth, alpha: [H, W]; c2w: [4, 4]; K: [3, 3]
    -> (points [M, 3] float64, valid [M] bool: opaque enough, not on a depth edge, inside the image).
    The depth is the render's at the keypoint's pixel; the ray goes through the keypoint's exact position.
    """
    H, W = depth.shape
    x = torch.from_numpy(xy).double()
    u, v = x[:, 0].floor().long(), x[:, 1].floor().long()
    valid = (u >= 1) & (u < W - 1) & (v >= 1) & (v < H - 1)
    u, v = u.clamp(1, W - 2), v.clamp(1, H - 2)
    z = depth.double()[v, u]
    patch = torch.stack([depth.double()[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], -1)
    valid &= alpha[v, u] >= min_alpha
    valid &= (patch.amax(-1) - patch.amin(-1)) < max_step * z
    valid &= z > 0
    rays = torch.cat((x, torch.ones(len(x), 1, dtype=torch.float64)), -1) @ torch.linalg.inv(K.double()).T
    cam = rays * z[:, None]
    pts = cam @ c2w[:3, :3].double().T + c2w[:3, 3].double()
    return pts, valid


def _pooled_embeddings(encoder, rgb: Tensor, mask: Tensor) -> Tensor:
    """[C, D] mean of the encoder's dense features of each render over `mask` [C, H, W], unit length."""
    from siren_ns.semantics import upsample

    out = []
    for i in range(len(rgb)):
        with torch.no_grad():
            f = encoder.encode(rgb[i : i + 1].clamp(0, 1))[0]
        f = upsample(f, rgb.shape[1], rgb.shape[2]).float()
        m = mask[i]
        out.append(f[m].mean(0) if m.any() else f.new_zeros(f.shape[-1]))
    return torch.nn.functional.normalize(torch.stack(out), dim=-1)


def _update_size(D: Sim3, centre: Tensor, extent: float) -> tuple[float, float]:
    """(rotation in degrees, displacement of `centre` [3] as a fraction of `extent`) of a residual D."""
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(D.R)) - 1) / 2))))
    return angle, float((D.apply(centre[None].double())[0] - centre.double()).norm()) / extent


def _solve_depth(matches, t_render, s_render, cams, keep_idx, cfg: FineConfig, ext: float, g) -> tuple[Sim3 | None, dict]:
    """Residual from matches lifted to 3D in both renders. matches: per kept pose (xy_t, xy_s) [M, 2] each."""
    P, Q, XS, XT, V = [], [], [], [], []
    for (xy_t, xy_s), c in zip(matches, keep_idx):
        if len(xy_t) == 0:
            continue
        qt, ok_t = lift_keypoints(xy_t, t_render.depth[c, ..., 0], t_render.alpha[c, ..., 0], cams.c2w[c], cams.K[c],
                                  cfg.min_alpha, cfg.max_depth_step)
        ps, ok_s = lift_keypoints(xy_s, s_render.depth[c, ..., 0], s_render.alpha[c, ..., 0], cams.c2w[c],
                                  cams.K[c], cfg.min_alpha, cfg.max_depth_step)
        ok = ok_t & ok_s
        P.append(ps[ok])
        Q.append(qt[ok])
        XS.append(torch.from_numpy(xy_s).double()[ok])
        XT.append(torch.from_numpy(xy_t).double()[ok])
        V.append(torch.full((int(ok.sum()),), c, dtype=torch.long))
    stats: dict = {"lifted": int(sum(len(p) for p in P))}
    if stats["lifted"] < max(3, cfg.min_inliers):
        return None, stats
    p, q, xy_s, xy_t, view = torch.cat(P), torch.cat(Q), torch.cat(XS), torch.cat(XT), torch.cat(V)
    rc = RansacConfig(inlier_threshold=cfg.inlier_threshold, coverage_voxel=cfg.inlier_threshold,
                      min_edge=0.02, max_hypotheses=4096, min_hypotheses=512)
    rr = ransac_sim3(p, q, torch.ones(len(p), dtype=torch.float64), ext, ext, rc, g)
    if rr is None:
        return None, stats
    stats.update(ransac_inliers=int(rr.inliers.sum()), ransac_deg=_update_size(rr.T_target_source, q.mean(0), ext)[0])
    # The closed form on lifted points inherits the depth renders' noise; reprojected into the pose it was
    # matched in, a point's depth error hardly moves it (both renders share the pose), so the 2D residuals pin
    # the rotation down far better. Started from no residual (the coarse estimate is close) and robust to the
    # matches the closed form rejected.
    keep = rr.inliers
    D, r2d = refine_reprojection(p[keep], q[keep], xy_s[keep], xy_t[keep], view[keep], cams, cfg.reprojection_threshold)
    inl = r2d < cfg.reprojection_threshold
    stats.update(inliers=int(inl.sum()), inlier_fraction=float(inl.sum()) / len(p),
                 reprojection_median_px=float(r2d[inl].median()) if inl.any() else float("nan"))
    return D, stats


def _project_with_jacobian(X: Tensor, proj: Tensor) -> tuple[Tensor, Tensor]:
    """X: [M, 3] world points, proj: [M, 3, 4] K [R | t] -> (pixels [M, 2], d pixels / d X [M, 2, 3])."""
    x = torch.einsum("mij,mj->mi", proj[:, :, :3], X) + proj[:, :, 3]
    z = x[:, 2:3].clamp_min(1e-9)
    uv = x[:, :2] / z
    J = (proj[:, :2, :3] - uv[:, :, None] * proj[:, 2:3, :3]) / z[:, :, None]
    return uv, J


@dataclass
class _Similarity:
    """D(X) = s R (X − c) + c + t about a fixed centre c (the matches' centroid)."""

    R: Tensor
    t: Tensor
    s: float

    def updated(self, delta: Tensor, c: Tensor) -> "_Similarity":
        """E ∘ D for the small similarity E(X) = e^σ Exp(ω) (X − c) + c + τ, delta = (ω [3], τ [3], σ)."""
        E = axis_angle_to_rotmat(delta[:3])
        scale = float(torch.exp(delta[6]))
        return _Similarity(E @ self.R, scale * (E @ self.t) + delta[3:6], scale * self.s)


def reprojection_residuals(D: _Similarity, c: Tensor, p: Tensor, q: Tensor, proj: Tensor, xy_t: Tensor, xy_s: Tensor,
                           jacobian: bool = False) -> tuple[Tensor, Tensor | None]:
    """Residuals π(D p) − xy_t and π(D⁻¹ q) − xy_s of each match in its pose, [M, 4], and (with `jacobian`) their
    derivatives [4M, 7] with respect to the update (ω, τ, σ) of `_Similarity.updated` at 0."""
    a = (p - c) @ D.R.T * D.s + D.t  # D p − c
    b = q - c
    fwd, back = a + c, ((b - D.t) @ D.R) / D.s + c
    uv_f, J_f = _project_with_jacobian(fwd, proj)
    uv_b, J_b = _project_with_jacobian(back, proj)
    r = torch.cat((uv_f - xy_t, uv_b - xy_s), -1)
    if not jacobian:
        return r, None
    eye = torch.eye(3, dtype=p.dtype).expand(len(p), 3, 3)
    # E(D p) moves D p by ω × a + τ + σ a; D⁻¹(E⁻¹ q) moves q by −(ω × b + τ + σ b), then by R^T / s.
    dfwd = torch.cat((-skew(a), eye, a[:, :, None]), -1)  # [M, 3, 7]
    dback = (D.R.T / D.s) @ torch.cat((skew(b), -eye, -b[:, :, None]), -1)
    J = torch.cat((J_f @ dfwd, J_b @ dback), 1)  # [M, 4, 7]
    return r, J.reshape(-1, 7)


def refine_reprojection(p: Tensor, q: Tensor, xy_s: Tensor, xy_t: Tensor, view: Tensor, cams: PinholeCameras,
                        threshold: float, iterations: int = 15, reselect: int = 2) -> tuple[Sim3, Tensor]:
    """The residual D (moved source → target) minimising the symmetric reprojection error of matched keypoints.

    p, q: [M, 3] the source and target ends of each match, lifted by their depth renders; xy_s, xy_t: [M, 2]
    their pixels; view: [M] the pose each was matched in. Residuals π(D p) − xy_t and π(D⁻¹ q) − xy_s in that
    pose, Huber-weighted (scale `threshold` pixels), Levenberg–Marquardt from D = identity (updates composed on
    the left, about the matches' centroid, with the Jacobian in closed form); then `reselect` times again on the
    matches whose errors are under `threshold` only (a Huber loss still lets far outliers pull).
    -> (D, per-match error [M]: the larger of its two, pixels)
    """
    # One [3, 4] projection per match: K [R | t] of the pose it was matched in.
    proj_all = (cams.K.double() @ torch.linalg.inv(cams.c2w.double())[:, :3])[view]
    c = q.mean(0)

    def huber(r: Tensor) -> Tensor:
        n = r.reshape(-1, 2).norm(dim=-1)
        return torch.where(n <= threshold, 0.5 * n * n, threshold * (n - 0.5 * threshold)).sum()

    def solve(D: _Similarity, keep: Tensor) -> _Similarity:
        m = tuple(v[keep] for v in (p, q, proj_all, xy_t, xy_s))
        r, J = reprojection_residuals(D, c, *m, jacobian=True)
        cost, damping = huber(r), 1e-4
        for _ in range(iterations):
            norm = r.reshape(-1, 2).norm(dim=-1).repeat_interleave(2)
            w = torch.where(norm <= threshold, torch.ones_like(norm), threshold / norm.clamp_min(1e-12))
            A = J.T @ (w[:, None] * J)
            b = -(J.T @ (w * r.reshape(-1)))
            while damping < 1e8:  # Levenberg–Marquardt: a step is taken only if it lowers the robust cost
                step = torch.linalg.solve(A + damping * torch.diag(A.diagonal().clamp_min(1e-12)), b)
                candidate = D.updated(step, c)
                r_new, _ = reprojection_residuals(candidate, c, *m)
                if huber(r_new) < cost:
                    D, cost, damping = candidate, huber(r_new), damping / 10
                    r, J = reprojection_residuals(D, c, *m, jacobian=True)
                    break
                damping *= 10
            else:
                break
            if float(step.abs().max()) < 1e-12:
                break
        return D

    def errors(D: _Similarity) -> Tensor:
        r, _ = reprojection_residuals(D, c, p, q, proj_all, xy_t, xy_s)
        return torch.maximum(r[:, :2].norm(dim=-1), r[:, 2:].norm(dim=-1))

    D = solve(_Similarity(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), 1.0),
              torch.ones(len(p), dtype=torch.bool))
    for _ in range(reselect):
        keep = errors(D) < threshold
        if int(keep.sum()) < 3:
            break
        D = solve(D, keep)
    return Sim3(D.s, D.R, c + D.t - D.s * (D.R @ c)), errors(D)


def _blur(img: Tensor, sigma: float) -> Tensor:
    """[C, H, W, K] images blurred by a Gaussian of `sigma` pixels (separable; unchanged for sigma 0)."""
    if sigma <= 0:
        return img
    r = max(1, int(3 * sigma))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=img.dtype) / sigma) ** 2)
    k = k / k.sum()
    C, H, W, K = img.shape
    x = img.permute(0, 3, 1, 2).reshape(C * K, 1, H, W)
    x = torch.nn.functional.conv2d(torch.nn.functional.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    x = torch.nn.functional.conv2d(torch.nn.functional.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return x.reshape(C, K, H, W).permute(0, 2, 3, 1)


def _gradients(img: Tensor) -> tuple[Tensor, Tensor]:
    """Central differences of [C, H, W, K] images along x and y (zero at the border)."""
    gx, gy = torch.zeros_like(img), torch.zeros_like(img)
    gx[:, :, 1:-1] = (img[:, :, 2:] - img[:, :, :-2]) / 2
    gy[:, 1:-1] = (img[:, 2:] - img[:, :-2]) / 2
    return gx, gy


def photometric_step(t_render, s_render, cams: PinholeCameras, centre: Tensor, sigma: float, min_alpha: float,
                     max_step: float, huber: float = 0.05) -> tuple[Sim3 | None, dict]:
    """One Gauss–Newton step of direct photometric alignment: the residual D (moved source → target) that, to
    first order, makes the source renders equal the target renders where both are opaque.

    Moving the source by D moves the surface point X seen at pixel p (from the source's depth render) to D X,
    which projects at p + J(p) δ, δ = (rotation ω [3], translation τ [3], log scale σ) about `centre` [3]; so
    I_s'(p) ≈ I_s(p) − ∇I · J(p) δ, and δ solves the Huber-weighted least squares of I_s − I_t − ∇I J δ, ∇I the
    mean of both images' gradients (symmetric, more accurate than either). Images blurred by `sigma` pixels
    first (a wider basin for larger residuals). -> (D or None when too few pixels, stats)
    """
    It, Is = _blur(t_render.rgb.double(), sigma), _blur(s_render.rgb.double(), sigma)
    gx_t, gy_t = _gradients(It)
    gx_s, gy_s = _gradients(Is)
    gx, gy = (gx_t + gx_s) / 2, (gy_t + gy_s) / 2
    depth = s_render.depth[..., 0].double()
    ok = (t_render.alpha[..., 0] >= min_alpha) & (s_render.alpha[..., 0] >= min_alpha) & (depth > 0)
    pad = torch.nn.functional.pad(depth[:, None], (1, 1, 1, 1), mode="replicate")
    local = torch.nn.functional.max_pool2d(pad, 3, 1) + torch.nn.functional.max_pool2d(-pad, 3, 1)
    ok &= local[:, 0] < max_step * depth
    ok[:, :2] = ok[:, -2:] = False
    ok[:, :, :2] = ok[:, :, -2:] = False
    c, v, u = torch.nonzero(ok, as_tuple=True)
    if len(c) < 100:
        return None, {"pixels": int(len(c))}
    K = cams.K.double()[c]
    c2w = cams.c2w.double()[c]
    z = depth[c, v, u]
    pix = torch.stack((u.double() + 0.5, v.double() + 0.5, torch.ones_like(z)), -1)
    Xc = torch.linalg.solve(K, pix[..., None])[..., 0] * z[:, None]  # camera frame
    X = torch.einsum("mij,mj->mi", c2w[:, :3, :3], Xc) + c2w[:, :3, 3]
    Rcw = c2w[:, :3, :3].transpose(1, 2)
    # dX/dδ in the world: rotation −[X−c]×, translation I, log scale X−c.
    d = X - centre
    zero = torch.zeros_like(d[:, 0])
    skew = torch.stack((torch.stack((zero, d[:, 2], -d[:, 1]), -1), torch.stack((-d[:, 2], zero, d[:, 0]), -1),
                        torch.stack((d[:, 1], -d[:, 0], zero), -1)), 1)  # −[d]×
    dX = torch.cat((skew, torch.eye(3, dtype=d.dtype).expand(len(d), 3, 3), d[:, :, None]), -1)  # [M, 3, 7]
    fx, fy = K[:, 0, 0], K[:, 1, 1]
    x, y, zc = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    Jpi = torch.zeros(len(z), 2, 3, dtype=torch.float64)
    Jpi[:, 0, 0], Jpi[:, 0, 2] = fx / zc, -fx * x / zc**2
    Jpi[:, 1, 1], Jpi[:, 1, 2] = fy / zc, -fy * y / zc**2
    Ju = Jpi @ Rcw @ dX  # [M, 2, 7] pixel motion per parameter
    g = torch.stack((gx[c, v, u], gy[c, v, u]), -1)  # [M, 3 channels, 2]
    A = (g @ Ju).reshape(-1, 7)  # [3M, 7]
    r = (Is[c, v, u] - It[c, v, u]).reshape(-1)
    w = torch.where(r.abs() <= huber, torch.ones_like(r), huber / r.abs().clamp_min(1e-12))
    N = A.T @ (w[:, None] * A)
    delta = torch.linalg.solve(N + 1e-9 * torch.diag(N.diagonal()), A.T @ (w * r))
    R = axis_angle_to_rotmat(delta[:3])
    sc = float(torch.exp(delta[6]))
    D = Sim3(sc, R, centre + delta[3:6] - sc * (R @ centre))
    return D, {"pixels": int(len(c)), "photometric_residual": float(r.abs().mean())}


def _solve_sfm(keypoints_t, keypoints_s, matches_idx, cams, keep_idx, cfg: FineConfig) -> tuple[Sim3 | None, dict]:
    from siren_ns.registration.sfm_align import SfmConfig, sfm_align

    kps, pairs, n = [], {}, len(keep_idx)
    for k in range(n):
        kps.append(keypoints_t[k][0])
    for k in range(n):
        kps.append(keypoints_s[k][0])
    for k, m in enumerate(matches_idx):
        if len(m):
            pairs[(k, n + k)] = m
    # Neighbouring poses of one map share much of what they see: their matches tie the model together.
    for k in range(n):
        for j in range(k + 1, n):
            for off, kp in ((0, keypoints_t), (n, keypoints_s)):
                m = mutual_ratio_matches(kp[k][1], kp[j][1], cfg.features.ratio)
                if len(m) >= 15:
                    pairs[(off + k, off + j)] = m
    c2w = cams.c2w[keep_idx].double().numpy()
    res = sfm_align(kps, pairs, np.array([0] * n + [1] * n), np.concatenate((c2w, c2w)),
                    cams.K[0].double().numpy(), cams.width, cams.height, SfmConfig())
    stats = {"registered": list(res.registered), "points": res.points, "reprojection_error": res.reprojection_error,
             "centre_residual": res.centre_residual, "sfm_reason": res.reason}
    if res.T_0_1 is not None:
        stats["inliers"] = res.points
    return res.T_0_1, stats


def camera_views(focus: Tensor, box: tuple[Tensor, Tensor, Tensor], T: Sim3, training: tuple,
                 cfg: FineConfig) -> tuple[PinholeCameras | None, dict]:
    """The fine stage's poses from the directions of the training cameras of both maps that see the overlap
    `focus` [P, 3] (target frame), looking at the centre of the overlap's box (centre [3], rotation [3, 3],
    half-sides [3]) from the distances of `box_views`, with the training camera's up: the captured side, seen
    like the planned poses. training = (source's, target's) `TrainingCameras` or None each, in their maps'
    frames; the source's are moved by T. -> (cameras or None when fewer than `cfg.min_camera_views` see the
    overlap, counts)"""
    src, tgt = training
    sets = [c for c in (tgt, None if src is None else src.moved(T)) if c is not None]
    info = {"training_cameras": sum(len(c) for c in sets)}
    if not sets:
        return None, info
    c2w = torch.cat([c.c2w.double() for c in sets])
    sample = focus[torch.randperm(len(focus), generator=torch.Generator().manual_seed(cfg.seed))[:2000]]
    K, size = torch.cat([c.K for c in sets]), torch.cat([c.size for c in sets])
    sees = seen_fraction(sample, c2w, K, size) >= cfg.min_view_overlap
    info["seeing_overlap"] = int(sees.sum())
    if info["seeing_overlap"] < cfg.min_camera_views:
        return None, info
    idx = torch.nonzero(sees).squeeze(-1)[spread_cameras(c2w[sees], cfg.views)]
    centre, _, half = box
    factor = torch.tensor([cfg.distances[i % len(cfg.distances)] for i in range(len(idx))], dtype=torch.float64)
    direction = torch.nn.functional.normalize(c2w[idx, :3, 3] - centre, dim=-1)
    eye = centre + fill_distance(half, cfg.fov_x_deg) * factor[:, None] * direction
    poses = look_at(eye, centre.expand(len(idx), 3), -c2w[idx, :3, 1])
    Ks = intrinsics(cfg.fov_x_deg, cfg.width, cfg.height).expand(len(idx), 3, 3).clone()
    return PinholeCameras(poses.float(), Ks, cfg.width, cfg.height), info


def refine(source: GaussianMap, target: GaussianMap, T_coarse: Sim3, cfg: FineConfig,
           progress: Callable[[str], None] = lambda stage: None, training: tuple = (None, None)) -> FineResult:
    """T_target_source refined from the coarse estimate (see the module's docstring). Never raises for lack of
    overlap or matches: the coarse transform is kept, with the reason. training: the (source's, target's)
    `TrainingCameras` in their maps' frames, or None each (`FineConfig.views_from`)."""
    t0 = time.perf_counter()
    seconds: dict = {}
    ext = target.robust_extent()
    source, target = source.to("cpu"), target.to("cpu")

    def keep_coarse(reason: str, views: dict, rounds: list, cost: float = float("nan")) -> FineResult:
        seconds["total"] = time.perf_counter() - t0
        return FineResult(T_coarse, False, False, reason, views, rounds, cost, cost, seconds)

    focus = overlap_points(source, target, T_coarse, cfg.overlap_radius * ext, cfg.min_opacity)
    if len(focus) < 20:
        return keep_coarse(f"only {len(focus)} target Gaussians lie next to the moved source: no overlap to render",
                           {"planned": 0, "kept": 0}, [])
    if cfg.views_from not in ("auto", "plan", "cameras"):
        raise ValueError(f"unknown fine-stage views {cfg.views_from!r}: expected 'auto', 'plan' or 'cameras'")
    centre, R, lo, hi = overlap_box(focus, cfg.enlarge)
    cams, views_info = None, {}
    if cfg.views_from != "plan":
        cams, views_info = camera_views(focus, (centre, R, hi), T_coarse, training, cfg)
        if cams is None and cfg.views_from == "cameras":
            return keep_coarse(f"only {views_info.get('seeing_overlap', 0)} of the maps' "
                               f"{views_info['training_cameras']} training cameras see the overlap (views_from "
                               f"'cameras', at least {cfg.min_camera_views} needed)", {"planned": 0, "kept": 0}, [])
    views_info["from"] = "planned" if cams is None else "training cameras"
    if cams is None:
        cams = box_views(centre, R, hi, cfg.views, cfg.width, cfg.height, cfg.distances, cfg.fov_x_deg,
                         seed=cfg.seed + 2)
    opaque = lambda m: m.select(m.opacities >= cfg.min_opacity).without_features()  # noqa: E731
    tgt = opaque(crop_to_box(target, centre, R, lo, hi))
    focus_centre = focus.mean(0)
    from siren_ns.registration.neighbours import NearestNeighbours
    from siren_ns.registration.polish import alignment_cost

    target_nn = NearestNeighbours(tgt.means.double())
    src_points = source.means[source.opacities >= cfg.min_opacity].double()
    src_points = src_points[in_box(T_coarse.apply(src_points), centre, R, lo, hi)]
    geometric_cost = lambda T: alignment_cost(target_nn, src_points, T, cfg.geometric_distance * ext)  # noqa: E731

    def render(gmap: GaussianMap) -> _Renders:
        """Renders on `cfg.device`, brought back to the CPU (flow, keypoints and solvers run there)."""
        with torch.no_grad():
            out = render_map(gmap.to(cfg.device), cams.to(cfg.device))
        return _Renders(out.rgb.cpu(), out.depth.cpu(), out.alpha.cpu())

    source_in_box = lambda T: opaque(crop_to_box(source, centre, R, lo, hi, T))  # noqa: E731
    render_source = lambda T: render(source_in_box(T))  # noqa: E731

    progress(f"fine stage: rendering both maps at {len(cams)} poses")
    t = time.perf_counter()
    with torch.no_grad():  # the two maps at once on a CPU
        t_render, s_render = map_views(render, [tgt, source_in_box(T_coarse)], cfg.device)
    seconds["render"] = time.perf_counter() - t

    # Pose filter: both maps draw enough of the view, and their renders look alike.
    drawn_t = (t_render.alpha[..., 0] > 0.5).flatten(1).float().mean(1)
    drawn_s = (s_render.alpha[..., 0] > 0.5).flatten(1).float().mean(1)
    keep = (drawn_t >= cfg.min_drawn) & (drawn_s >= cfg.min_drawn)
    views = dict(views_info, planned=len(cams), too_little_drawn=int((~keep).sum()))
    encoder_name = target.encoder if target.encoder else "xfeat"
    try:
        from siren_ns.semantics import get_encoder

        enc = get_encoder(encoder_name)
        both = (t_render.alpha[..., 0] > 0.5) & (s_render.alpha[..., 0] > 0.5)
        sim = (_pooled_embeddings(enc, t_render.rgb, both) * _pooled_embeddings(enc, s_render.rgb, both)).sum(-1)
        views["similarity"] = [round(float(x), 3) for x in sim]
        dissimilar = keep & (sim < cfg.min_similarity)
        views["dissimilar"] = int(dissimilar.sum())
        keep &= ~dissimilar
        views["embedding"] = enc.name
    except Exception as e:  # noqa: BLE001 - the filter is an aid; without an encoder every drawn pose stays
        views["embedding"] = f"none ({type(e).__name__}: {e})"
    keep_idx = torch.nonzero(keep).squeeze(-1).tolist()
    views["kept"] = len(keep_idx)
    if len(keep_idx) < 2:
        cost0, _ = photometric_cost(t_render, s_render)
        return keep_coarse(f"only {len(keep_idx)} of {len(cams)} poses show both maps alike (too little drawn: "
                           f"{views['too_little_drawn']}, dissimilar: {views.get('dissimilar', 0)})", views, [], cost0)

    if cfg.solver == "sfm" and cfg.features.method != "sift":
        raise ValueError("the 'sfm' fine solver needs SIFT features (--fine-stage.features.method sift)")
    t = time.perf_counter()
    kp_t = []
    keypoints = cfg.features.method in ("sift", "xfeat")
    if keypoints:
        progress(f"fine stage: {cfg.features.method} keypoints of {len(keep_idx)} target renders")
        kp_t = [extract(t_render.rgb[c], cfg.features) for c in keep_idx]
    elif cfg.features.method != "flow":
        raise ValueError(f"unknown local feature method {cfg.features.method!r}: expected 'flow', 'sift' or 'xfeat'")
    seconds["features"] = time.perf_counter() - t

    g = torch.Generator().manual_seed(cfg.seed)
    rounds: list[dict] = []
    estimates: list[tuple[float, Sim3]] = []
    T = T_coarse
    confirmed = False
    stop = "rounds exhausted"
    raised = lambda g, than: g > than * (1 + cfg.geometric_tolerance)  # noqa: E731
    raises_both = lambda g: raised(g, estimates[-1][1]) and raised(g, estimates[0][1])  # the last and the coarse's
    polished_estimates: list[Sim3] = []
    for k in range(cfg.rounds + 1):
        gcost = geometric_cost(T)
        floor_info = {}
        if k > 0 and raises_both(gcost) and cfg.polish.enabled:
            # The renders may have moved the transform into another basin of the geometric cost (on the hard suite
            # it is flat over tenths of a degree): judge the round at that basin's floor, which ICP reaches from
            # there, if it lies clearly below the coarse result's (by more than the tolerance) and ICP does not only
            # return to the last estimate. Within the tolerance the renders' own bias would decide.
            t = time.perf_counter()
            pr = polish_icp(src_points, tgt.means.double(), T, ext, cfg.polish, target=target_nn)
            floor = geometric_cost(pr.T_target_source)
            seconds["polish"] = seconds.get("polish", 0.0) + time.perf_counter() - t
            moved = _update_size(pr.T_target_source @ estimates[-1][2].inverse(), focus_centre, ext)
            floor_info = {"geometric_cost_after_polish": floor, "polished_from_last_deg": moved[0],
                          "polished_from_last_translation": moved[1]}
            if pr.accepted and raised(estimates[0][1], floor) and (moved[0] > cfg.tolerance_deg or
                                                                   moved[1] > cfg.tolerance_translation):
                T, gcost, floor_info["polished_before_judging"] = pr.T_target_source, floor, True
                polished_estimates.append(T)
        if k > 0:
            if raises_both(gcost):
                # Refused whatever its renders show, and never better than the coarse result: not rendered.
                rounds.append({"geometric_cost": gcost, **floor_info})
                stop = f"round {k} raised the alignment cost"
                break
            progress(f"fine stage: round {k}: re-rendering the source")
            t = time.perf_counter()
            s_render = render_source(T)
            seconds["render"] += time.perf_counter() - t
        cost, pixels = photometric_cost(t_render, s_render)
        estimates.append((cost, gcost, T, s_render))
        info: dict = {"cost": cost, "geometric_cost": gcost, "pixels": pixels, **floor_info}
        rounds.append(info)
        if k > 0 and (cost > estimates[-2][0] or raised(gcost, estimates[-2][1])):
            stop = f"round {k} raised the alignment cost"
            break
        if k == cfg.rounds:
            break
        t = time.perf_counter()
        if cfg.solver == "photometric":
            sigma = cfg.blur_pixels[min(k, len(cfg.blur_pixels) - 1)]
            progress(f"fine stage: round {k + 1}: direct photometric step (blur {sigma} px)")
            D, stats = photometric_step(_subset(t_render, keep_idx), _subset(s_render, keep_idx), cams[keep_idx],
                                        focus_centre, sigma, cfg.min_alpha, cfg.max_depth_step)
            stats["inliers"] = stats["pixels"]
            seconds["solve"] = seconds.get("solve", 0.0) + time.perf_counter() - t
        elif keypoints:
            kp_s = [extract(s_render.rgb[c], cfg.features) for c in keep_idx]
            size = (cfg.width, cfg.height)
            m_idx = [match_keypoints(a, b, size, cfg.features) for a, b in zip(kp_t, kp_s)]
            matches = [(a[0][m[:, 0]], b[0][m[:, 1]]) for a, b, m in zip(kp_t, kp_s, m_idx)]
            info["keypoints"] = int(sum(len(a[0]) for a in kp_s))
        else:
            both = (t_render.alpha[..., 0] > 0.5) & (s_render.alpha[..., 0] > 0.5)
            matches = [flow_matches(t_render.rgb[c], s_render.rgb[c], both[c], cfg.features) for c in keep_idx]
        if cfg.solver != "photometric":
            info["matches"] = int(sum(len(m[0]) for m in matches))
            if matches and info["matches"]:
                disp = np.concatenate([np.linalg.norm(a - b, axis=1) for a, b in matches if len(a)])
                info["matches_within_2px"] = float((disp < 2.0).mean())
            seconds["features"] += time.perf_counter() - t
            t = time.perf_counter()
            progress(f"fine stage: round {k + 1}: solving the residual ({cfg.solver})")
            if cfg.solver == "depth":
                D, stats = _solve_depth(matches, t_render, s_render, cams, keep_idx, cfg, ext, g)
            elif cfg.solver == "sfm":
                D, stats = _solve_sfm(kp_t, kp_s, m_idx, cams, keep_idx, cfg)
            else:
                raise ValueError(f"unknown fine solver {cfg.solver!r}: expected 'depth', 'photometric' or 'sfm'")
            seconds["solve"] = seconds.get("solve", 0.0) + time.perf_counter() - t
        info.update(stats)
        if D is None:
            stop = f"round {k + 1}: the matches gave no residual ({stats})"
            break
        angle, shift = _update_size(D, focus_centre, ext)
        info.update(update_deg=angle, update_translation=shift, update_scale=D.s)
        n_inl, frac = stats.get("inliers", 0), stats.get("inlier_fraction", 1.0)
        if n_inl < cfg.min_inliers or frac < cfg.min_inlier_fraction:
            stop = (f"round {k + 1}: {n_inl} matches ({frac:.0%}) agree with a residual (at least {cfg.min_inliers} "
                    f"and {cfg.min_inlier_fraction:.0%} needed)")
            break
        if angle > cfg.max_update_deg or shift > cfg.max_update_translation:
            stop = (f"round {k + 1}: the residual ({angle:.2f}°, {shift:.1%} of the extent) is too large to be a "
                    f"refinement")
            break
        confirmed = True
        T = D @ T
        if angle < cfg.tolerance_deg and shift < cfg.tolerance_translation:
            stop = f"converged in round {k + 1}"
            break

    # Never worse: a refinement replaces the coarse transform only if it lowers the photometric cost and does
    # not raise the geometric one (the objective the coarse stage's ICP polish minimised; lowers it, unless
    # the photometric gain is clear).
    cost_before, gcost_before, _, _ = estimates[0]
    clear = lambda e: e[0] < cost_before * (1 - cfg.min_photometric_gain)  # noqa: E731
    better = [e for e in estimates[1:]
              if e[0] < cost_before and (not raised(e[1], gcost_before) if clear(e) else e[1] < gcost_before)]
    best_cost, best_gcost, best_T, s_render = min(better, key=lambda e: e[0]) if better else estimates[0]
    if best_T is not T_coarse and cfg.polish.enabled and not any(best_T is P for P in polished_estimates):
        # ICP on the centres, started at the renders' optimum, can be point-accurate; but two separately trained
        # maps' centres need not coincide (on the stock splatfacto fox pair it took a refined 0.06° to 0.16° and
        # the scale error from 0.01 % to 0.9 %), so it is kept only if the renders agree at least as well.
        progress("fine stage: polishing the refined transform with scaled ICP")
        pr = polish_icp(src_points, tgt.means.double(), best_T, ext, cfg.polish, target=target_nn)
        kept = False
        if pr.accepted:
            t = time.perf_counter()
            p_render = render_source(pr.T_target_source)
            seconds["render"] += time.perf_counter() - t
            p_cost, _ = photometric_cost(t_render, p_render)
            if p_cost <= best_cost:
                kept, best_T, best_cost, s_render = True, pr.T_target_source, p_cost, p_render
                best_gcost = geometric_cost(best_T)
        stop += (", polished by ICP" if kept else ", ICP polish not kept" if not pr.accepted
                 else ", ICP polish not kept (it raised the photometric cost)")
    refined = best_T is not T_coarse
    progress("fine stage: checking that both maps' renders agree")
    agreement = render_agreement(t_render, s_render, keep_idx, cfg.features)
    confirmed = confirmed and agreement >= cfg.min_render_agreement
    costs = (f"photometric cost {cost_before:.4f} → {best_cost:.4f}, geometric {gcost_before:.4f} → "
             f"{best_gcost:.4f}")
    if refined:
        reason = f"refined ({stop}; {costs})"
    elif not confirmed:
        reason = (f"the coarse transform is kept, but the renders cannot confirm it ({stop}; "
                  f"{agreement:.0%} of the overlap's pixels agree, at least {cfg.min_render_agreement:.0%} needed)")
    else:
        reason = f"the coarse transform is kept: no refinement lowered both alignment costs ({stop})"
    views["render_agreement"] = agreement
    seconds["total"] = time.perf_counter() - t0
    return FineResult(best_T, refined, confirmed, reason, views, rounds, cost_before, best_cost, seconds,
                      agreement)
