"""Parity of our pure-torch rasterizer (run on the CPU) with gsplat 1.4.0's CUDA kernels.

Needs a CUDA GPU; skipped elsewhere. Set SIREN_PARITY_JSON=path to record the measured errors.
"""

from __future__ import annotations

import json
import os

import pytest
import torch

from siren_ns.render import rasterize
from siren_ns.render.cameras import orbit_cameras

from conftest import random_map

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU and gsplat's kernels"),
]
_RESULTS: dict = {}


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm().clamp_min(1e-12)).item()


@pytest.fixture(scope="module", autouse=True)
def _record():
    yield
    path = os.environ.get("SIREN_PARITY_JSON")
    if path:
        with open(path, "w") as f:
            json.dump(_RESULTS, f, indent=2)


@pytest.mark.parametrize("sh_degree,n_features,seed", [(0, 0, 0), (3, 0, 1), (3, 8, 2)])
def test_torch_cpu_matches_gsplat_cuda(sh_degree, n_features, seed):
    gmap = random_map(3000, sh_degree=sh_degree, n_features=n_features, seed=seed, spread=0.6, size=0.03)
    cams = orbit_cameras(torch.zeros(3), 2.5, 2, width=96, height=72, fov_x_deg=55)
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]])
    weights = {k: torch.randn(2, 72, 96, c, generator=torch.Generator().manual_seed(seed)) for k, c in
               (("rgb", 3), ("depth", 1), ("alpha", 1), ("features", max(n_features, 1)))}

    def run(device, backend):
        leaves = [t.to(device).clone().requires_grad_() for t in
                  (gmap.means, gmap.quats, gmap.log_scales, gmap.opacity_logits[:, 0], gmap.sh)]
        feats = gmap.features.float().to(device).requires_grad_() if n_features else None
        out = rasterize(
            leaves[0], leaves[1], leaves[2].exp(), torch.sigmoid(leaves[3]), leaves[4],
            cams.viewmats.to(device), cams.K.to(device), cams.width, cams.height, sh_degree=sh_degree,
            features=feats, backgrounds=bg.to(device), absgrad=True, backend=backend,
        )
        out.info["means2d"].retain_grad()
        loss = (out.rgb * weights["rgb"].to(device)).sum() + (out.alpha * weights["alpha"].to(device)).sum()
        loss = loss + (out.depth * out.alpha * weights["depth"].to(device)).sum()
        if feats is not None:
            loss = loss + (out.features * weights["features"].to(device)).sum()
        loss.backward()
        grads = [p.grad.cpu() for p in leaves] + ([feats.grad.cpu()] if feats is not None else [])
        m2d = out.info["means2d"]
        return out, grads, m2d.grad.cpu(), m2d.absgrad.cpu()

    ours, g_ours, m2d_ours, abs_ours = run("cpu", "torch")
    ref, g_ref, m2d_ref, abs_ref = run("cuda", "gsplat")
    rec = {
        "rgb_max_abs": (ours.rgb - ref.rgb.cpu()).abs().max().item(),
        "rgb_mean_abs": (ours.rgb - ref.rgb.cpu()).abs().mean().item(),
        "alpha_max_abs": (ours.alpha - ref.alpha.cpu()).abs().max().item(),
        "depth_rel": _rel(ours.depth * ours.alpha, (ref.depth * ref.alpha).cpu()),
        "radii_mismatch": int((ours.info["radii"] != ref.info["radii"].cpu()).sum()),
        "grad_rel": [_rel(a, b) for a, b in zip(g_ours, g_ref)],
        "means2d_grad_rel": _rel(m2d_ours, m2d_ref),
        "absgrad_rel": _rel(abs_ours, abs_ref),
    }
    if n_features:
        rec["features_rel"] = _rel(ours.features, ref.features.cpu())
    _RESULTS[f"sh{sh_degree}_feat{n_features}_seed{seed}"] = rec
    print(rec)
    assert rec["rgb_mean_abs"] < 1e-4 and rec["rgb_max_abs"] < 2e-2
    assert rec["alpha_max_abs"] < 2e-2 and rec["depth_rel"] < 1e-3
    assert rec["radii_mismatch"] <= 3
    assert max(rec["grad_rel"]) < 2e-2 and rec["means2d_grad_rel"] < 2e-2 and rec["absgrad_rel"] < 2e-2
    if n_features:
        assert rec["features_rel"] < 1e-3


def test_depth_only_render_on_cuda_matches_the_cpus():
    from siren_ns.render import render_map

    gmap = random_map(3000, sh_degree=3, seed=4, spread=0.6, size=0.03)
    cams = orbit_cameras(torch.zeros(3), 2.5, 3, width=96, height=72, fov_x_deg=55)
    ours = render_map(gmap, cams, depth_only=True)
    ref = render_map(gmap.to("cuda"), cams, depth_only=True)
    assert ours.rgb is None and ref.rgb is None
    assert (ours.alpha - ref.alpha.cpu()).abs().max() < 2e-2
    assert _rel(ours.depth * ours.alpha, (ref.depth * ref.alpha).cpu()) < 1e-3


def test_hash_grid_cuda_matches_cpu():
    from siren_ns.method.hashgrid import HashGridEncoding

    enc = HashGridEncoding(num_levels=16, log2_hashmap_size=19)
    x = torch.rand(5000, 3, generator=torch.Generator().manual_seed(0))
    up = torch.randn(5000, 32, generator=torch.Generator().manual_seed(1))
    (enc(x) * up).sum().backward()
    cpu_out, cpu_grad = enc(x).detach(), enc.hash_table.grad.clone()
    enc.hash_table.grad = None
    enc = enc.cuda()
    out = enc(x.cuda())
    (out * up.cuda()).sum().backward()
    rec = {"out_rel": _rel(out.detach().cpu(), cpu_out), "grad_rel": _rel(enc.hash_table.grad.cpu(), cpu_grad)}
    _RESULTS["hash_grid_cuda_vs_cpu"] = rec
    assert rec["out_rel"] < 1e-6
    assert rec["grad_rel"] < 1e-5


def test_cuda_graphed_semantic_loss_matches_eager_and_never_syncs():
    """Five Adam steps of the semantic field, eager and CUDA-graphed (the model's own code path):
    same losses and parameters; the graphed steps make no host sync."""
    import copy
    from types import SimpleNamespace

    from siren_ns.method.field import SemanticField
    from siren_ns.method.model import SemanticSplatfactoModel

    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    eager_field = SemanticField(aabb, 64, implementation="torch").cuda()
    graph_field = copy.deepcopy(eager_field)

    def namespace(field, graph):
        cfg = SimpleNamespace(semantic_cuda_graph=graph, semantic_moves_geometry=False, semantic_l2_weight=1.0,
                              semantic_cos_weight=0.5)
        ns = SimpleNamespace(config=cfg, semantic_field=field)
        ns._graphed_semantic_loss = lambda *a: SemanticSplatfactoModel._graphed_semantic_loss(ns, *a)
        return ns

    models = [namespace(eager_field, False), namespace(graph_field, True)]
    opts = [torch.optim.Adam(m.semantic_field.parameters(), lr=1e-2, eps=1e-15) for m in models]
    g = torch.Generator(device="cuda").manual_seed(3)
    loss_rel = []
    for step in range(6):
        pts = torch.randn(4096, 3, device="cuda", generator=g) * 1.5
        tgt = torch.nn.functional.normalize(torch.randn(4096, 64, device="cuda", generator=g), dim=-1)
        w = (torch.rand(4096, device="cuda", generator=g) > 0.2).float()
        losses = []
        for m, opt in zip(models, opts):
            opt.zero_grad()
            if step >= 2 and m.config.semantic_cuda_graph:
                torch.cuda.set_sync_debug_mode("error")
            try:
                l2, cos = SemanticSplatfactoModel._semantic_loss(m, pts, tgt, w)
                (l2 + cos).backward()
                opt.step()
            finally:
                torch.cuda.set_sync_debug_mode(0)
            losses.append(torch.stack((l2, cos)).detach())
        loss_rel.append(_rel(losses[1], losses[0]))
        assert loss_rel[-1] < 1e-4, (step, losses)
    assert len(graph_field.__dict__.get("_semantic_graphs", {})) == 0  # graphs live on the model, not the field
    assert len(models[1].__dict__["_semantic_graphs"]) == 1
    # (Atomic adds into the table's gradient sum in a varying order, and Adam with eps 1e-15 turns
    # round-off-sized gradients into full steps: parameters agree closely, not bit for bit.)
    param_rel = [_rel(b.detach(), a.detach()) for a, b in zip(eager_field.parameters(), graph_field.parameters())]
    _RESULTS["cuda_graph_vs_eager"] = {"loss_rel_max": max(loss_rel), "param_rel_max": max(param_rel)}
    assert max(param_rel) < 2e-3


def test_coarse_stage_with_the_similarity_pass_on_cuda_matches_the_cpu():
    import dataclasses

    from siren_ns.bench.pairs import SUITES, make_registration_pair
    from siren_ns.registration.pipeline import CoarseConfig, register_pair
    from siren_ns.registration.similarity import mutual_top_k

    g = torch.Generator().manual_seed(5)
    a = torch.nn.functional.normalize(torch.randn(5000, 64, generator=g), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(6000, 64, generator=g), dim=-1)
    cpu, gpu = mutual_top_k(a, b, 16), mutual_top_k(a.cuda(), b.cuda(), 16)
    for c, d in zip(cpu, gpu):
        assert torch.allclose(c.sims, d.sims.cpu(), atol=1e-5)
        assert (c.idx == d.idx.cpu()).float().mean() > 0.999  # a swap between near-equal cosines is allowed
    cfg = SUITES["easy"](0)
    pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=16_000)))
    # the semantic route: the geometric one needs open3d, which a GPU machine's image may lack
    on_cpu = register_pair(pair.source, pair.target, CoarseConfig(route="semantic"))
    on_gpu = register_pair(pair.source, pair.target, CoarseConfig(route="semantic", device="cuda"))
    assert on_cpu.trusted and on_gpu.trusted
    R = on_cpu.T_target_source.R.double() @ on_gpu.T_target_source.R.double().T
    assert torch.rad2deg(torch.acos(((torch.trace(R) - 1) / 2).clamp(-1, 1))) < 0.05
    assert abs(on_cpu.T_target_source.s / on_gpu.T_target_source.s - 1) < 1e-3


def test_ransac_polish_and_dedupe_on_cuda_match_the_cpu():
    """The coarse stage's solvers on the GPU: same seed, same hypotheses (drawn on the CPU), so the same result
    within float round-off; the brute-force neighbour search against the k-d tree."""
    from siren_ns.geometry.sim3 import Sim3
    from siren_ns.registration.neighbours import NearestNeighbours
    from siren_ns.registration.polish import PolishConfig, polish_icp
    from siren_ns.registration.ransac import RansacConfig, ransac_sim3

    g = torch.Generator().manual_seed(3)
    q = torch.rand(4000, 3, generator=g, dtype=torch.float64) * 5
    T_true = Sim3(2.0, torch.linalg.matrix_exp(torch.tensor([[0, -0.4, 0.2], [0.4, 0, -0.1], [-0.2, 0.1, 0]],
                                                             dtype=torch.float64)), torch.tensor([3.0, 1.0, -2.0]))
    p = T_true.inverse().apply(q) + 0.01 * torch.randn(4000, 3, generator=g, dtype=torch.float64)
    p[:2000] = torch.rand(2000, 3, generator=g, dtype=torch.float64) * 3  # half outliers
    w = torch.ones(4000, dtype=torch.float64)
    res = [ransac_sim3(p, q, w, 3.0, 5.0, RansacConfig(), torch.Generator().manual_seed(0), dev)
           for dev in ("cpu", "cuda")]
    assert res[0].hypotheses == res[1].hypotheses
    assert (res[0].T_target_source.matrix() - res[1].T_target_source.matrix()).abs().max() < 1e-6
    assert (res[0].inliers != res[1].inliers).sum() <= 2  # a pair on the threshold may flip
    pol = [polish_icp(p[2000:].to(dev), q[2000:].to(dev), res[0].T_target_source, 5.0, PolishConfig())
           for dev in ("cpu", "cuda")]
    assert (pol[0].T_target_source.matrix() - pol[1].T_target_source.matrix()).abs().max() < 1e-9
    x = torch.rand(50_000, 3, generator=g, dtype=torch.float64) * 5
    d_cpu, j_cpu = NearestNeighbours(q).query(x, 0.2)
    d_gpu, j_gpu = NearestNeighbours(q.cuda()).query(x.cuda(), 0.2)
    assert torch.allclose(d_cpu, d_gpu.cpu(), atol=1e-12, rtol=0) and (j_cpu != j_gpu.cpu()).sum() <= 2


def test_subspace_similarity_search_on_cuda_matches_the_cpu():
    from siren_ns.registration.similarity import mutual_top_k

    g = torch.Generator().manual_seed(6)
    W = torch.randn(24, 512, generator=g) / 24 ** 0.5
    F = torch.nn.functional.normalize(torch.randn(9000, 24, generator=g) @ W
                                      + 0.3 * torch.randn(9000, 512, generator=g) / 512 ** 0.5, dim=-1)
    a, b = F[:4000], F[4000:]
    cpu, gpu = mutual_top_k(a, b, 16, search_dims=64), mutual_top_k(a.cuda(), b.cuda(), 16, search_dims=64)
    for c, d in zip(cpu, gpu):
        assert torch.allclose(c.sims, d.sims.cpu(), atol=1e-5)
        assert (c.idx == d.idx.cpu()).float().mean() > 0.999
