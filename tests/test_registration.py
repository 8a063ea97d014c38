"""Coarse registration: closed form, RANSAC, similarity search, matching, the pipeline on generated pairs."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from siren_ns.bench.pairs import SUITES, make_registration_pair, mirrored
from siren_ns.geometry.metrics import rotation_error_deg, scale_error_pct, translation_error_pct
from siren_ns.geometry.quaternions import quat_to_rotmat
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.closed_form import SIGNED_PERMUTATIONS, det3, resolve_axis_labels, solve_sim3
from siren_ns.registration.fuse import FuseConfig, fuse
from siren_ns.registration.extract import ExtractConfig, match_subset
from siren_ns.registration.match import MatchConfig, match
from siren_ns.registration import pipeline as P
from siren_ns.registration.pipeline import CoarseConfig, RegistrationError, register_pair
from siren_ns.registration.polish import PolishConfig
from siren_ns.registration.ransac import RansacConfig, ransac_sim3
from siren_ns.registration.similarity import crowd, mutual_top_k, top_k_grouped


def _objective(s, R, t, p, q, w, Hp=None, Hq=None, lam=0.0):
    r = s * p @ R.T + t - q
    f = 0.5 * (w * (r**2).sum(-1)).sum()
    if lam:
        f += 0.5 * lam * (w * ((s * R @ Hp - Hq) ** 2).sum((-2, -1))).sum()
    return f


def _numerical_minimum(p, q, w, Hp=None, Hq=None, lam=0.0, seed=0):
    """Generic optimiser over (log s, rotation vector, t), best of several starts: the reference."""
    P, Q, W = p.numpy(), q.numpy(), w.numpy()
    A, B = (None, None) if Hp is None else (Hp.numpy(), Hq.numpy())

    def f(x):
        s, R, t = np.exp(x[0]), Rotation.from_rotvec(x[1:4]).as_matrix(), x[4:]
        r = s * P @ R.T + t - Q
        v = 0.5 * (W * (r**2).sum(-1)).sum()
        if lam:
            v += 0.5 * lam * (W * ((s * np.einsum("ij,njk->nik", R, A) - B) ** 2).sum((-2, -1))).sum()
        return v

    rng = np.random.default_rng(seed)
    best = None
    for _ in range(12):
        x0 = np.concatenate(([0.0], Rotation.random(random_state=rng).as_rotvec(), np.zeros(3)))
        r = minimize(f, x0, method="BFGS", options={"gtol": 1e-12, "maxiter": 5000})
        if best is None or r.fun < best.fun:
            best = r
    return best.fun


@pytest.mark.parametrize("lam", [0.0, 1.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_closed_form_is_the_minimum_of_the_objective(lam, seed):
    g = torch.Generator().manual_seed(seed)
    n = 40
    T = Sim3.random(g, scale_range=(0.5, 2.0), max_translation=3.0)
    p = torch.randn(n, 3, generator=g, dtype=torch.float64)
    q = T.apply(p) + 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    w = torch.rand(n, generator=g, dtype=torch.float64) * 2 - 0.3  # some negative: clamped to 0
    Hp = Hq = None
    if lam:
        Hp = 0.3 * torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
        Hq = T.s * T.R @ Hp + 0.05 * torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
    s, R, t = solve_sim3(p[None], q[None], w[None], None if Hp is None else Hp[None],
                         None if Hq is None else Hq[None], lam)
    wc = w.clamp_min(0)
    ours = _objective(s[0], R[0], t[0], p, q, wc, Hp, Hq, lam).item()
    ref = _numerical_minimum(p, q, wc, Hp, Hq, lam, seed)
    assert ours <= ref + 1e-7 * max(1.0, abs(ref))
    assert ours >= ref - 1e-6 * max(1.0, abs(ref))  # and the reference is not beaten by much either
    assert torch.det(R[0]) == pytest.approx(1.0)


def test_closed_form_exact_on_noise_free_pairs_any_frame():
    g = torch.Generator().manual_seed(3)
    for scale in [0.1, 0.7, 3.0, 10.0]:
        T = Sim3.random(g, scale_range=(scale, scale), max_translation=1e4)
        p = torch.randn(30, 3, generator=g, dtype=torch.float64) * 5 + 2e3  # far from its origin too
        s, R, t = solve_sim3(p[None], T.apply(p)[None])
        est = Sim3(float(s[0]), R[0], t[0])
        assert rotation_error_deg(est.R, T.R) < 1e-5  # arccos resolves ~1e-6 degrees near 0
        assert scale_error_pct(est, T) < 1e-8
        assert (est.apply(p) - T.apply(p)).norm(dim=-1).max() < 1e-6 * T.s * 1e3


def test_closed_form_fixes_reflections():
    g = torch.Generator().manual_seed(4)
    p = torch.randn(20, 3, generator=g, dtype=torch.float64)
    q = p * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a mirror image: best proper rotation
    _, R, _ = solve_sim3(p[None], q[None])
    assert torch.det(R[0]).item() == pytest.approx(1.0)


def test_det3_is_the_determinant():
    g = torch.Generator().manual_seed(6)
    A = torch.randn(4, 5, 3, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(det3(A), torch.linalg.det(A), rtol=1e-12, atol=1e-12)
    Q = torch.linalg.qr(torch.randn(200, 3, 3, generator=g, dtype=torch.float64))[0]
    assert torch.equal(det3(Q).sign(), torch.linalg.det(Q).sign())  # the sign solve_sim3 reads


def test_axis_labels_resolved_against_the_rotation():
    g = torch.Generator().manual_seed(5)
    T = Sim3.random(g)
    Hq = torch.linalg.qr(torch.randn(50, 3, 3, generator=g, dtype=torch.float64))[0]
    Hq = Hq * torch.det(Hq)[:, None, None].sign() * torch.tensor([0.5, 0.2, 0.05], dtype=torch.float64)
    Hp_true = T.R.T @ Hq  # so that R Hp = Hq
    G = SIGNED_PERMUTATIONS[torch.randint(0, 24, (50,), generator=g)]
    Hp = Hp_true @ G  # the same covariances, labelled differently
    assert torch.allclose(Hp @ Hp.transpose(-1, -2), Hp_true @ Hp_true.transpose(-1, -2))
    fixed = resolve_axis_labels(Hp[None], Hq[None], T.R[None])[0]
    assert torch.allclose(fixed, Hp_true, atol=1e-12)


def test_ransac_recovers_with_90_percent_outliers_and_a_structured_decoy():
    g = torch.Generator().manual_seed(6)
    n = 4000
    T_true = Sim3.random(g, scale_range=(0.2, 5.0), max_translation=50.0)
    T_decoy = Sim3.random(g, scale_range=(0.2, 5.0), max_translation=50.0)
    p = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 4.0, 1.0], dtype=torch.float64)
    q = T_true.apply(p)
    n_true, n_decoy = n // 10, 3 * n // 10
    kind = torch.randperm(n, generator=g)
    decoy = kind[n_true:n_true + n_decoy]
    outlier = kind[n_true + n_decoy:]
    # the decoy: like a repeated object, a consistent wrong transform supported in one place
    p[decoy] = torch.tensor([1.0, 1.0, 0.5], dtype=torch.float64) + 0.3 * torch.rand(n_decoy, 3, generator=g, dtype=torch.float64)
    q[decoy] = T_decoy.apply(p[decoy])
    q[outlier] = q[torch.randint(0, n, (len(outlier),), generator=g)] + 0.01 * torch.randn(len(outlier), 3, generator=g, dtype=torch.float64)
    ext_t = (q[kind[:n_true]].amax(0) - q[kind[:n_true]].amin(0)).norm().item()
    ext_s = (p.amax(0) - p.amin(0)).norm().item()
    res = ransac_sim3(p, q, torch.ones(n, dtype=torch.float64), ext_s, ext_t, RansacConfig(inlier_threshold=0.01), g)
    assert rotation_error_deg(res.T_target_source.R, T_true.R) < 1e-4
    assert scale_error_pct(res.T_target_source, T_true) < 1e-4
    inl = res.inliers
    assert inl[kind[:n_true]].all() and not inl[decoy].any()
    # the same run scored by inlier count would have chosen the decoy: the test is not trivial
    count_true = ((T_true.apply(p) - q).norm(dim=-1) < 0.01 * ext_t).sum()
    count_decoy = ((T_decoy.apply(p) - q).norm(dim=-1) < 0.01 * ext_t).sum()
    assert count_decoy > 2 * count_true


def _symmetric_pairs(share_second: float, g: torch.Generator):
    """Pairs over a spread-out slab: a share explained by T, the rest by T after a 180° turn about the slab's
    normal through its centre (what a floor-symmetric scene's correspondences do), 20 % random."""
    n = 3000
    T = Sim3.random(g, scale_range=(0.5, 2.0), max_translation=10.0)
    p = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 4.0, 1.0], dtype=torch.float64)
    turn = Sim3(1.0, torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)),
                torch.tensor([4.0, 4.0, 0.0], dtype=torch.float64))
    kind = torch.rand(n, generator=g)
    q = T.apply(p)
    second = (kind >= 0.8 * (1 - share_second)) & (kind < 0.8)
    q[second] = (T @ turn).apply(p[second])
    q[kind >= 0.8] = q[torch.randint(0, n, (int((kind >= 0.8).sum()),), generator=g)]
    ext_t, ext_s = (q.amax(0) - q.amin(0)).norm().item(), (p.amax(0) - p.amin(0)).norm().item()
    return p, q, T, ext_s, ext_t


@pytest.mark.parametrize("share_second,ambiguous", [(0.0, False), (0.4, True)])
def test_ransac_reports_a_distinct_runner_up(share_second, ambiguous):
    g = torch.Generator().manual_seed(11)
    p, q, T, ext_s, ext_t = _symmetric_pairs(share_second, g)
    res = ransac_sim3(p, q, torch.ones(len(p), dtype=torch.float64), ext_s, ext_t, RansacConfig(inlier_threshold=0.01), g)
    assert rotation_error_deg(res.T_target_source.R, T.R) < 1e-3
    ratio = res.runner_up_coverage / res.coverage
    if ambiguous:  # 40 % of the structured pairs back the turned transform: about 0.67 of the winner's support
        assert 0.4 < ratio < 0.9 and abs(res.runner_up_angle_deg - 180) < 1, (ratio, res.runner_up_angle_deg)
        turned = T.R @ torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        assert rotation_error_deg(res.runner_up.R, turned) < 1e-3 and abs(res.runner_up.s / T.s - 1) < 1e-4
        stats = {"inlier_fraction": 0.5, "coverage_voxels": res.coverage, "coverage_fraction": 0.5,
                 "ransac_coverage": res.coverage, "runner_up_coverage": res.runner_up_coverage,
                 "runner_up_angle_deg": res.runner_up_angle_deg}
        trusted, reason = P._support_verdict(stats, CoarseConfig())
        assert not trusted and "nearly as well" in reason
    else:
        assert ratio < 0.1 and (res.runner_up is None) == (res.runner_up_coverage == 0), ratio


def test_ransac_is_reproducible():
    g = torch.Generator().manual_seed(7)
    T = Sim3.random(g)
    p = torch.randn(500, 3, generator=g, dtype=torch.float64)
    q = T.apply(p)
    q[250:] = torch.randn(250, 3, generator=g, dtype=torch.float64)
    runs = [ransac_sim3(p, q, torch.ones(500), 3.0, 3.0, RansacConfig(), torch.Generator().manual_seed(1)) for _ in range(2)]
    assert torch.equal(runs[0].T_target_source.R, runs[1].T_target_source.R)


def test_mutual_top_k_equals_brute_force():
    g = torch.Generator().manual_seed(8)
    a = torch.nn.functional.normalize(torch.randn(3000, 32, generator=g), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(2500, 32, generator=g), dim=-1)
    ab, ba = mutual_top_k(a, b, 5, chunk=700)
    S = a @ b.T
    assert torch.equal(ab.idx, S.topk(5, 1).indices)
    v, j = S.T.topk(5, 1)
    assert torch.allclose(ba.sims, v) and torch.equal(ba.idx, j)


@pytest.mark.parametrize("m, group", [(3000, 64), (3008, 64), (2111, 32), (500, 64), (1100, 8)])
def test_grouped_top_k_is_torch_topk_ties_included(m, group):
    """The group-maxima top-k against torch.topk over whole rows: same values, same columns, on rows full of
    ties (values on a coarse grid, equal maxima in many groups, a row of equal values, -inf) and widths that
    are not a multiple of the group."""
    g = torch.Generator().manual_seed(11)
    x = torch.randn(300, m, generator=g)
    x[:100] = torch.round(x[:100] * 4) / 4  # many ties at every rank
    x[100:150, ::97] = 10.0  # equal maxima in many groups
    x[150] = 0.5
    x[151, :] = float("-inf")
    x[151, 5] = 1.0
    for k in (1, 5, 16):
        v, j = top_k_grouped(x, k, group)
        rv, rj = torch.topk(x, k, dim=1)
        assert torch.equal(v, rv) and torch.equal(j, rj), k
    v, j = top_k_grouped(x[200:], 16, group)  # rows without ties: the gathered entries alone answer
    assert torch.equal(j, torch.topk(x[200:], 16, dim=1).indices)


def test_crowd_is_the_fraction_within_the_margin():
    g = torch.Generator().manual_seed(12)
    a = torch.nn.functional.normalize(torch.randn(5000, 16, generator=g), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(3000, 16, generator=g), dim=-1)
    best = (a @ b.T).amax(1)
    for chunk in (4096, 777):
        got = crowd(a, b[:1000], best, 0.3, chunk)
        assert torch.equal(got, (a @ b[:1000].T >= (best - 0.3)[:, None]).float().mean(1))


def test_mutual_top_k_in_a_subspace_finds_the_exact_partners_with_exact_similarities():
    """Wide features with the low-rank structure of dense features of one scene: the principal-subspace search
    returns the brute-force partners for all but a bounded few rows, each with its exact cosine."""
    g = torch.Generator().manual_seed(10)
    W = torch.randn(24, 256, generator=g) / 24 ** 0.5
    F = torch.nn.functional.normalize(torch.randn(5000, 24, generator=g) @ W
                                      + 0.3 * torch.randn(5000, 256, generator=g) / 16, dim=-1)
    a, b = F[:2600], F[2600:]
    S = a @ b.T
    for (got, exact_sims), (ref_v, ref_j) in zip(
            ((mutual_top_k(a, b, 8, chunk=700, search_dims=32)[0], S), (mutual_top_k(a, b, 8, search_dims=32)[1], S.T)),
            (S.topk(8, 1), S.T.topk(8, 1))):
        assert torch.allclose(got.sims, torch.gather(exact_sims, 1, got.idx), atol=1e-5)  # exact cosines
        assert (got.sims[:, :-1] >= got.sims[:, 1:] - 1e-6).all()  # descending
        same = torch.tensor([set(x.tolist()) == set(y.tolist()) for x, y in zip(got.idx, ref_j)])
        assert same.float().mean() > 0.99, same.float().mean()
        assert (got.idx[:, 0] == ref_j[:, 0]).float().mean() > 0.995
    exact = mutual_top_k(a, b, 8)
    assert torch.equal(mutual_top_k(a, b, 8, search_dims=256)[0].idx, exact[0].idx)  # not wider: exact search


def test_match_pairs_are_unique_within_distance_and_weighted():
    g = torch.Generator().manual_seed(9)
    a = torch.nn.functional.normalize(torch.randn(400, 16, generator=g), dim=-1)
    b = torch.cat((a + 0.01 * torch.randn(400, 16, generator=g), torch.randn(100, 16, generator=g)))
    b = torch.nn.functional.normalize(b, dim=-1)
    ab, ba = mutual_top_k(a, b, 8)
    sel_s, sel_t = torch.ones(400, dtype=torch.bool), torch.ones(500, dtype=torch.bool)
    sel_t[:50] = False
    m = match(ab, ba, sel_s, sel_t, MatchConfig(per_source=3, max_distance=0.05), g)
    key = m.source * 500 + m.target
    assert len(torch.unique(key)) == len(key)
    assert not torch.isin(m.target, torch.arange(50)).any()
    assert (m.weight >= 0).all()
    assert torch.allclose(m.weight, (a[m.source] * b[m.target]).sum(-1).clamp_min(0), atol=1e-5)
    own = m.source[m.target == m.source]
    assert len(own) >= 0.8 * 350  # each selected source Gaussian finds its twin


def _small(suite, seed, **kw):
    cfg = SUITES[suite](seed)
    cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=16_000), **kw)
    return make_registration_pair(cfg)


def _errors(res, pair):
    T, G = res.T_target_source, pair.T_target_source
    pts = pair.source.means[pair.source_in_overlap].double()
    return rotation_error_deg(T.R, G.R), translation_error_pct(T, G, pts, pair.target.robust_extent()), scale_error_pct(T, G)


@pytest.mark.parametrize("suite,seed", [("easy", 0), ("hard", 1)])
def test_siren_r_registers_generated_pairs(suite, seed):
    pair = _small(suite, seed)
    res = register_pair(pair.source, pair.target, CoarseConfig())
    re, te, se = _errors(res, pair)
    assert res.trusted, res.reason
    assert re < 1.0 and te < 1.0 and se < 2.0, (re, te, se)


def test_maps_far_from_the_origin_register_as_well_as_near_it():
    """A georeferenced frame: positions of a million units, stored in float32 as a .ply holds them (quantised
    by 1/16 there, 1 % of this map's extent). The maps are worked on centred, so the renders of the depth check
    and the fine stage keep what precision the positions have (uncentred, the fine stage cannot confirm)."""
    from siren_ns.registration.fine import FineConfig

    pair = _small("easy", 0)
    far = Sim3(1.0, torch.eye(3), torch.tensor([1.0e6, -2.0e5, 3.0e4], dtype=torch.float64))
    source = pair.source.transformed(far)
    res = register_pair(source, pair.target, CoarseConfig(), fine=FineConfig(views=8, width=192, height=144))
    moved = dataclasses.replace(pair, source=source, T_target_source=pair.T_target_source @ far.inverse())
    re, te, se = _errors(res, moved)
    assert res.trusted and res.fine["confirmed"], res.reason
    assert re < 1.0 and te < 1.0 and se < 2.0, (re, te, se)
    reported = Sim3.from_dict(res.routes[res.route]["T_target_source"])  # in the frames the maps were given in
    pts = source.means[pair.source_in_overlap].double()
    off = (reported.apply(pts) - moved.T_target_source.apply(pts)).norm(dim=-1).mean()
    assert off < 0.01 * pair.target.robust_extent()


@pytest.mark.parametrize("agreement,confirmed,trusted", [(0.2, True, True), (0.1, True, False), (0.2, False, False)])
def test_local_support_is_trusted_only_when_the_fine_stage_vouches_for_it(monkeypatch, agreement, confirmed, trusted):
    """A correct result whose support covers less of the matched voxels than `min_coverage_fraction` (raised here
    above what any pair reaches) is trusted when the fine stage confirms it with enough agreeing pixels."""
    from siren_ns.registration import fine as F

    def stub(source, target, T, cfg, progress, training=(None, None)):
        return F.FineResult(T, False, confirmed, "stub", {}, [], 0.1, 0.1, {}, render_agreement=agreement)

    monkeypatch.setattr(F, "refine", stub)
    pair = _small("easy", 0)
    cfg = CoarseConfig(route="semantic", min_coverage_fraction=1.01)  # no support is enough alone
    res = register_pair(pair.source, pair.target, cfg, fine=F.FineConfig())
    assert res.trusted == trusted and res.fine["vouched_for_local_support"] == trusted, res.reason
    assert ("but the fine stage confirms it" in res.reason) == trusted
    assert "support above the thresholds" not in res.reason  # it is not, without the voucher
    assert rotation_error_deg(res.T_target_source.R, pair.T_target_source.R) < 1.0
    if trusted:
        assert not register_pair(pair.source, pair.target, cfg).trusted  # no fine stage, no voucher
        floor = dataclasses.replace(cfg, confirmed_min_coverage_fraction=1.005)  # support under the floor too
        assert not register_pair(pair.source, pair.target, floor, fine=F.FineConfig()).trusted


def test_disjoint_maps_are_not_trusted():
    pair = _small("easy", 0, overlap=0.0)
    res = register_pair(pair.source, pair.target, CoarseConfig())
    assert not res.trusted
    assert "overlap" in res.reason or "local" in res.reason


def test_mirrored_map_reflects_means_and_covariances():
    gmap = _small("easy", 0).source
    m = mirrored(gmap)
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    c = gmap.means.double().mean(0)
    assert torch.allclose(m.means.double(), (gmap.means.double() - c) @ M + c, atol=1e-5)
    R, R2 = quat_to_rotmat(gmap.quats.double()), quat_to_rotmat(m.quats.double())
    assert torch.allclose(R2, M @ R @ M, atol=1e-6)
    assert torch.linalg.det(R2).sub(1).abs().max() < 1e-6  # still proper rotations: M Σ M = (M R M) S² (M R M)ᵀ
    assert torch.allclose(mirrored(m).means, gmap.means, atol=1e-5)


def test_a_mirrored_source_is_not_trusted():
    pair = _small("easy", 0)
    res = register_pair(mirrored(pair.source), pair.target, CoarseConfig())
    assert not res.trusted, res.reason


def test_maps_without_features_are_refused_by_the_semantic_route():
    pair = _small("easy", 0)
    with pytest.raises(RegistrationError, match="no per-Gaussian features"):
        register_pair(dataclasses.replace(pair.source, features=None), pair.target, CoarseConfig(route="semantic"))


def test_geometric_route_registers_plain_maps_and_auto_falls_back_to_it():
    pair = _small("easy", 0)
    plain_s, plain_t = pair.source.without_features(), pair.target.without_features()
    res = register_pair(plain_s, plain_t, CoarseConfig())
    re, te, se = _errors(res, pair)
    assert res.route == "geometric" and set(res.routes) == {"geometric"}
    assert re < 1.0 and te < 1.0 and se < 2.0, (res.reason, re, te, se)
    # FPFH matches land all over the target, so their coverage fraction is lower than semantic matches' at the
    # same result: this one is right, and trusted or refused only by the coverage check.
    assert res.trusted or "cover" in res.reason, res.reason
    assert res.routes["geometric"]["counts"]["flat_normals"]["target"] > 0.5  # the generator's Gaussians are discs


def test_auto_route_tries_every_route_and_reports_each():
    pair = _small("easy", 1)
    res = register_pair(pair.source, pair.target, CoarseConfig())
    assert {"semantic", "geometric"} <= set(res.routes)
    assert res.trusted and res.routes[res.route]["trusted"]
    for r in res.routes.values():
        assert {"inlier_fraction", "coverage_fraction"} <= set(r["support"])
        assert not r["trusted"] or r["support"]["depth_agreement"] >= CoarseConfig().verify.min_agreement
    assert _errors(res, pair)[0] < 1.0


def test_identical_features_fall_back_to_geometry_or_refuse_with_a_reason():
    pair = _small("easy", 2)
    same = lambda m: dataclasses.replace(m, features=torch.ones_like(m.features))  # noqa: E731
    with pytest.raises(RegistrationError, match="all identical"):
        register_pair(same(pair.source), same(pair.target), CoarseConfig(route="semantic"))
    res = register_pair(same(pair.source), same(pair.target), CoarseConfig())
    assert res.route == "geometric" and "all identical" in res.routes["semantic"]["reason"]


def test_ransac_returns_none_when_every_minimal_set_is_degenerate():
    line = torch.linspace(0, 1, 200, dtype=torch.float64)[:, None] * torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    assert ransac_sim3(line, 2 * line, torch.ones(200), 3.0, 3.0, RansacConfig(), torch.Generator()) is None
    pts = torch.randn(200, 3, dtype=torch.float64)
    assert ransac_sim3(pts, pts, torch.zeros(200), 3.0, 3.0, RansacConfig(), torch.Generator()) is None


@pytest.mark.parametrize("suite,seed", [("hard", 1)])  # easy-0 passes too, in 3x the time
def test_depth_agreement_separates_the_truth_from_wrong_transforms(suite, seed):
    from siren_ns.registration.verify import VerifyConfig, depth_agreement
    from siren_ns.render.view_planning import principal_frame

    pair = _small(suite, seed)
    T, ext = pair.T_target_source, pair.target.robust_extent()
    focus = T.apply(pair.source.means[pair.source_in_overlap].double())
    cfg = VerifyConfig()
    truth = depth_agreement(pair.source, pair.target, T, focus, cfg, ext)
    assert truth.pixels > 1000 and truth.agreement > cfg.min_agreement + 0.2, truth
    c = focus.mean(0)
    _, axes, _, _ = principal_frame(focus)
    for k in range(3):  # 30° about each principal axis of the overlap, the least-spread one (a floor's normal) too
        R = torch.from_numpy(Rotation.from_rotvec(math.radians(30) * axes[:, k].numpy()).as_matrix())
        wrong = Sim3(1.0, R, c - R @ c) @ T
        assert depth_agreement(pair.source, pair.target, wrong, focus, cfg, ext).agreement < truth.agreement - 0.2
    for d in torch.eye(3, dtype=torch.float64):  # 5 % of the extent along each axis
        shifted = Sim3(1.0, torch.eye(3, dtype=torch.float64), 0.05 * ext * d) @ T
        assert depth_agreement(pair.source, pair.target, shifted, focus, cfg, ext).agreement < truth.agreement - 0.2


def test_fuse_moves_the_source_and_keeps_features():
    pair = _small("easy", 2)
    fused, dropped = fuse(pair.target, pair.source, pair.T_target_source, FuseConfig(dedupe_radius=0.0))
    assert dropped == 0 and len(fused) == len(pair.source) + len(pair.target)
    assert torch.allclose(fused.means[len(pair.target):].double(), pair.T_target_source.apply(pair.source.means.double()),
                          atol=1e-3 * pair.target.robust_extent())
    assert fused.features is not None and fused.features.shape[0] == len(fused)
    deduped, dropped = fuse(pair.target, pair.source, pair.T_target_source, FuseConfig(dedupe_radius=0.01))
    assert 0 < dropped < len(pair.source) and len(deduped) == len(fused) - dropped


def test_fpfh_mixing_and_inflate_deflate_options():
    pair = _small("easy", 3)
    cfg = CoarseConfig(route="semantic")
    cfg = dataclasses.replace(cfg, match=dataclasses.replace(cfg.match, fpfh_weight=0.5),
                              extract=dataclasses.replace(cfg.extract, inflate_radius=0.01, deflate_neighbours=8))
    res = register_pair(pair.source, pair.target, cfg)
    re, te, _ = _errors(res, pair)
    assert res.trusted and re < 1.0 and te < 1.0
    assert "inflated" in res.rule and "outliers removed" in res.rule


def test_pooled_correspondences_are_tried_when_no_route_is_trusted_alone():
    pair = _small("easy", 4)
    res = register_pair(pair.source, pair.target, CoarseConfig(min_inlier_fraction=0.99))
    assert set(res.routes) == {"semantic", "geometric", "union"} and not res.trusted
    assert res.routes["union"]["counts"]["matched_pairs"] == (res.routes["semantic"]["counts"]["matched_pairs"]
                                                               + res.routes["geometric"]["counts"]["matched_pairs"])
    from siren_ns.registration.report import report_markdown

    union = res.routes["union"]  # a pooled winner once broke report.md (it has no selection counts)
    doc = {"source": "b.ply", "target": "a.ply", "trusted": False, "reason": union["reason"], "rule": res.rule,
           "route": "union", "T_target_source": union["T_target_source"], "support": union["support"],
           "counts": {**res.counts, **union["counts"]}, "routes": res.routes, "seconds": res.seconds, "pictures": []}
    doc["counts"].pop("selected", None)
    assert "union" in report_markdown("t", [doc], {"gaussians": 1, "config": "c", "ply": "p"})


def test_support_on_one_plane_is_not_trusted():
    """A disjoint easy pair once slid along its floor was trusted: all its agreeing pairs lay on the floor."""
    from siren_ns.registration.pipeline import _depth_verdict
    from siren_ns.render.view_planning import principal_frame

    pair = _small("easy", 0)
    T, ext = pair.T_target_source, pair.target.robust_extent()
    focus = T.apply(pair.source.means[pair.source_in_overlap].double())
    ok, _ = _depth_verdict(pair.source, pair.target, T, ext, focus, CoarseConfig(), {})
    assert ok
    _, axes, _, _ = principal_frame(focus)
    c, n = focus.mean(0), axes[:, 2]
    flat = focus - ((focus - c) @ n)[:, None] * n
    stats = {}
    ok, why = _depth_verdict(pair.source, pair.target, T, ext, flat, CoarseConfig(), stats)
    assert not ok and "one plane" in why and stats["inlier_thickness"] < 1e-3
    # A slab 3 % of the extent thick, as the support of a plain hard pair turned 180° about its floor's normal
    slab = flat + (torch.rand(len(flat), 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64) - 0.5) \
        * 0.03 * ext * n
    stats = {}
    ok, why = _depth_verdict(pair.source, pair.target, T, ext, slab, CoarseConfig(), stats)
    assert not ok and "one plane" in why and 0.02 < stats["inlier_thickness"] < 0.04


def _plane_inliers_reference(points, tolerance, hypotheses, seed):
    """Slow reference of dominant_plane's RANSAC step: loops over the same seeded triples, largest inlier count."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(len(points), (hypotheses, 3), generator=g)
    best = -1
    for a, b, c in idx.tolist():
        n = torch.linalg.cross(points[b] - points[a], points[c] - points[a])
        if n.norm() < 1e-9:
            continue
        n = n / n.norm()
        best = max(best, int(((points - points[a]) @ n).abs().lt(tolerance).sum()))
    return best


def test_dominant_plane_finds_a_floor_among_clutter_and_none_in_a_blob():
    from siren_ns.registration.verify import dominant_plane

    g = torch.Generator().manual_seed(3)
    n_true = torch.tensor([0.2, -0.3, 0.93], dtype=torch.float64)
    n_true /= n_true.norm()
    basis = torch.linalg.svd(n_true[None]).Vh[1:]  # two directions in the plane
    on = (torch.rand(600, 2, generator=g, dtype=torch.float64) * 4 - 2) @ basis + 0.7 * n_true
    on += 0.002 * torch.randn(600, 3, generator=g, dtype=torch.float64)
    clutter = torch.randn(400, 3, generator=g, dtype=torch.float64)
    points = torch.cat((on, clutter))
    plane = dominant_plane(points, tolerance=0.01, min_fraction=0.4)
    assert plane is not None
    sign = torch.sign(plane[:3] @ n_true)
    assert torch.allclose(sign * plane[:3], n_true, atol=5e-3)
    assert abs(sign * plane[3] + 0.7) < 5e-3
    inliers = int(((points @ plane[:3] + plane[3]).abs() < 0.01).sum())
    reference = _plane_inliers_reference(points, 0.01, 200, 0)
    assert inliers >= 0.98 * reference  # the refit may gain or lose a few points at the band's edge
    assert dominant_plane(clutter, tolerance=0.01, min_fraction=0.4) is None
    assert dominant_plane(points[:50], tolerance=0.01, min_fraction=0.1) is None  # too few to tell


def test_squared_residuals_match_the_direct_form():
    """The matrix-product expansion that scores RANSAC's hypotheses against ‖s R p + t − q‖² computed directly
    (in float64): float32 round-off may move a pair across the threshold only within a thin band around it."""
    from siren_ns.registration.ransac import _residuals, squared_residuals

    g = torch.Generator().manual_seed(4)
    p, q = torch.randn(3000, 3, generator=g), torch.randn(3000, 3, generator=g)
    p, q = p - p.mean(0), q - q.mean(0)
    B = 64
    R = torch.linalg.qr(torch.randn(B, 3, 3, generator=g)).Q
    R = R * torch.sign(torch.linalg.det(R))[:, None, None]
    s, t = torch.rand(B, generator=g) * 2 + 0.2, torch.randn(B, 3, generator=g) * 0.3
    direct = _residuals(s.double(), R.double(), t.double(), p.double(), q.double()) ** 2
    fast = squared_residuals(s, R, t, p, q)
    assert fast.dtype == torch.float32 and fast.shape == (B, 3000)
    assert (fast > -2e-5 * float(direct.max())).all()
    torch.testing.assert_close(fast.double(), direct, atol=2e-5 * float(direct.max()), rtol=0)
    thr2 = float(direct.median())
    flipped = (fast < thr2) != (direct < thr2)
    assert ((direct - thr2).abs()[flipped] < 2e-5 * float(direct.max())).all()


def _turned_decoy(pair, g):
    """The source's features overwritten, where the source turned 180° about its floor's normal lands on target
    Gaussians, by those Gaussians' features: the semantic matches then back the half-turn (what lifted features
    on a checkered floor do), while the geometry still says the truth. -> (decoy source, T_wrong)"""
    from scipy.spatial import cKDTree

    from siren_ns.registration.verify import dominant_plane

    src = pair.source
    x = src.means.double()
    plane = dominant_plane(src.means, 0.01 * src.robust_extent(), 0.2)
    n = plane[:3].double()
    overlap_centre = x[pair.source_in_overlap].mean(0)
    R_turn = 2 * torch.outer(n, n) - torch.eye(3, dtype=torch.float64)  # 180° about n
    turn = Sim3(1.0, R_turn, overlap_centre - R_turn @ overlap_centre)
    T_wrong = pair.T_target_source @ turn
    dist, j = cKDTree(pair.target.means.double().numpy()).query(T_wrong.apply(x).numpy())
    hit = torch.from_numpy(dist < 0.01 * pair.target.robust_extent())
    feats = src.features.clone()
    j = torch.from_numpy(j)[hit]
    feats[hit] = (pair.target.features[j].float() + 0.05 * torch.randn(len(j), feats.shape[1], generator=g)).to(feats.dtype)
    return dataclasses.replace(src, features=feats), T_wrong


def test_a_half_turn_backed_by_the_features_loses_the_contest_to_the_geometry():
    pair = _small("hard", 1)
    decoy, T_wrong = _turned_decoy(pair, torch.Generator().manual_seed(3))
    res = register_pair(decoy, pair.target, CoarseConfig())
    sem = Sim3.from_dict(res.routes["semantic"]["T_target_source"])
    assert rotation_error_deg(sem.R, T_wrong.R) < 5, "the decoy must lead the semantic route to the half-turn"
    re, te, se = _errors(res, pair)
    assert res.trusted and re < 2.0 and te < 1.0, (res.reason, re, te)  # the geometric route's coarse accuracy
    assert res.support["contest_winner"] == "geometric", res.support.get("contest")
    agreements = {c["label"]: c["depth_agreement"] for c in res.support["contest"]}
    assert agreements["geometric"] >= agreements["semantic"] + CoarseConfig().contest.margin, agreements


def test_a_contest_won_by_a_route_refused_before_its_depth_check_reports_every_depth_figure():
    """Every route refused on support: the candidate that draws best takes their place, and transform.json and
    report.md get all its depth figures (computed in the contest, not in its route's verdict; a missing one
    was a KeyError in report.md)."""
    cfg = SUITES["easy"](0)
    pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=8000)))
    (source, c_s), (target, c_t) = pair.source.centred(), pair.target.centred()
    T_true = Sim3(1.0, torch.eye(3), -c_t) @ pair.T_target_source @ Sim3(1.0, torch.eye(3), c_s)
    g = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(source), generator=g)[:3000]
    inside = torch.nonzero(pair.source_in_overlap[idx]).squeeze(-1)
    p = source.means[idx[inside]].double()
    sets = {"semantic": P._Correspondences(p, T_true.apply(p), torch.ones(len(p), dtype=torch.float64), {}),
            "geometric": P._Correspondences(p, T_true.apply(p), torch.ones(len(p), dtype=torch.float64), {})}
    turned = Sim3(1.0, torch.tensor(Rotation.from_euler("z", 40, degrees=True).as_matrix()), torch.zeros(3)) @ T_true
    coverage_only = {"inlier_fraction": 0.2, "coverage_voxels": 50, "coverage_fraction": 0.15}
    results = {"semantic": P.RouteResult("semantic", T_true, False, "too local", {}, dict(coverage_only)),
               "geometric": P.RouteResult("geometric", turned, False, "too local", {}, dict(coverage_only, coverage_fraction=0.2))}
    cand = torch.arange(len(source)), torch.arange(len(target))
    ccfg = CoarseConfig(polish=dataclasses.replace(CoarseConfig().polish, enabled=False))
    won, by_contest = P._contest(results["geometric"], results, sets, source, target, *cand, ccfg, lambda s: None)
    assert by_contest and won.trusted and won.route == "semantic"
    for key in ("depth_agreement", "depth_pixels", "depth_views", "depth_shared_coverage", "inlier_thickness"):
        assert key in won.support, key
    assert won.support["depth_agreement"] >= 0.7


def test_matching_runs_on_a_subset_and_the_polish_on_every_candidate(monkeypatch):
    pair = _small("easy", 1)
    polished = []
    real = P.polish_icp
    monkeypatch.setattr(P, "polish_icp", lambda src, *a, **k: polished.append(len(src)) or real(src, *a, **k))
    cfg = CoarseConfig(route="semantic", extract=dataclasses.replace(ExtractConfig(), match_gaussians=5000))
    res = register_pair(pair.source, pair.target, cfg)
    assert res.trusted, res.reason
    assert res.counts["selected"]["source"] <= 0.4 * 5000 + 1 and res.counts["selected"]["target"] <= 0.4 * 5000 + 1
    assert polished and all(n == res.counts["filtered"]["source"] > 5000 for n in polished)
    assert _errors(res, pair)[0] < 0.5


def test_match_subset_is_seeded_sorted_and_within_the_candidates():
    idx = torch.arange(0, 30_000, 3)
    cfg = dataclasses.replace(ExtractConfig(), match_gaussians=1000)
    a = match_subset(idx, cfg, torch.Generator().manual_seed(0))
    assert len(a) == 1000 and torch.isin(a, idx).all() and (a.diff() > 0).all()
    assert torch.equal(a, match_subset(idx, cfg, torch.Generator().manual_seed(0)))
    assert torch.equal(match_subset(idx[:900], cfg, torch.Generator()), idx[:900])


def test_a_route_landing_on_a_trusted_result_is_neither_polished_nor_checked_again(monkeypatch):
    pair = _small("easy", 1)
    polished = []
    real = P.polish_icp
    monkeypatch.setattr(P, "polish_icp", lambda *a, **k: polished.append(1) or real(*a, **k))
    res = register_pair(pair.source, pair.target, CoarseConfig())
    sem, geo = res.routes["semantic"], res.routes["geometric"]
    assert sem["trusted"] and res.route == "semantic"
    assert "pose of the semantic route's trusted result" in geo["reason"] and not geo["trusted"]
    assert "depth_agreement" not in geo["support"] and geo["support"]["inlier_fraction"] > 0
    R = lambda r: torch.tensor(r["T_target_source"]["rotation"], dtype=torch.float64)  # noqa: E731
    assert rotation_error_deg(R(sem), R(geo)) < CoarseConfig().ransac.distinct_deg
    runner_ups = sum("runner-up" in c["label"] for c in res.support.get("contest", []))  # polished in the contest
    assert len(polished) == 1 + runner_ups
    # Each route draws from its own stream: the geometric route alone, unpolished, solves the same transform.
    alone = register_pair(pair.source, pair.target, CoarseConfig(route="geometric", polish=PolishConfig(enabled=False)))
    assert torch.equal(R(alone.routes["geometric"]), R(geo))


def test_a_target_s_free_space_renders_are_reused_with_the_same_figures(monkeypatch):
    from siren_ns.registration import verify

    pair = _small("easy", 1)
    rendered = []
    real = verify.seen_space
    monkeypatch.setattr(verify, "seen_space", lambda m, *a, **k: rendered.append(len(m)) or real(m, *a, **k))
    seen: dict = {}
    first = register_pair(pair.source, pair.target, CoarseConfig(route="semantic"), seen=seen)
    assert len(rendered) == 2 and set(seen) == {"source", "target"}
    again = register_pair(pair.source, pair.target, CoarseConfig(route="semantic"), seen={"target": seen["target"]})
    assert len(rendered) == 3  # the source's alone
    assert again.support["free_space_violations"] == first.support["free_space_violations"]
    assert torch.equal(again.T_target_source.R, first.T_target_source.R)
