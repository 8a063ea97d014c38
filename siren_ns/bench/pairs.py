"""Two overlapping maps of one synthetic scene, each in its own frame, with the true transform between them.

The benchmark suites of `scripts/bench_coarse.py` (easy, hard) are presets of `PairConfig`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from siren_ns.bench.synthetic import SceneConfig, gaussians_from_surfaces, make_layout, sample_surfaces
from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sh_rotation import rgb_to_sh
from siren_ns.geometry.sim3 import Sim3


@dataclass
class PairConfig:
    """Two crops of one scene, sampled independently, with floaters, in unrelated frames."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    """The scene both maps show; `scene.n_gaussians` is the target map's density over the whole scene."""
    overlap: float = 0.5
    """Width of the band both crops contain, as a fraction of the scene's width along the cut. 0: disjoint,
    with a gap between the crops as wide as the largest object, so that no object is in both."""
    source_density: float = 1.0
    """Source map's Gaussian density relative to the target's."""
    floaters: float = 0.1
    """Floaters added to each map, as a fraction of its Gaussians: random blobs with plausible features."""
    jitter: float = 0.0
    """Position noise of every Gaussian, in units of its local sample spacing (a trained map is not crisp)."""
    scale_range: tuple[float, float] = (0.2, 5.0)
    """Range of the source frame's scale relative to the scene (log-uniform)."""
    max_translation: float = 10.0
    """Largest translation of either frame, in scene sizes."""
    seed: int = 0
    """Seed of the cut direction, the samplings, the floaters and both frames."""


@dataclass
class RegistrationPair:
    source: GaussianMap
    """The source map, in its own frame."""
    target: GaussianMap
    """The target map, in its own frame."""
    T_target_source: Sim3
    """Ground truth."""
    source_in_overlap: Tensor
    """[N_source] bool: the Gaussian lies in the band both crops contain (floaters excluded)."""
    T_target_scene: Sim3
    """Where the target frame puts the scene (for references of the whole scene: `scene_reference`)."""


def easy_suite(seed: int) -> PairConfig:
    """50 % overlap, 10 % floaters, crisp geometry, no repeated objects."""
    return PairConfig(scene=SceneConfig(seed=seed, n_gaussians=20_000, n_objects=10), overlap=0.5, floaters=0.1, seed=seed)


def hard_suite(seed: int) -> PairConfig:
    """25 % overlap, 30 % floaters, jittered positions, half the objects repeated, different densities."""
    return PairConfig(scene=SceneConfig(seed=seed, n_gaussians=20_000, n_objects=10, n_repeated=5, feature_noise=0.35),
                      overlap=0.25, floaters=0.3, jitter=0.5, source_density=0.6, seed=seed)


SUITES = {"easy": easy_suite, "hard": hard_suite}


def _add_floaters(gmap: GaussianMap, fraction: float, lo: Tensor, hi: Tensor, g: torch.Generator) -> GaussianMap:
    """Random Gaussians in the box [lo, hi], of random size and colour, with features copied (plus noise) from
    random Gaussians of the map: floaters of a trained map sit in its semantic field, so they look plausible."""
    n = int(round(fraction * len(gmap)))
    if n == 0:
        return gmap
    f32 = torch.float32
    means = lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=torch.float64)
    base = gmap.log_scales.float().mean(0)
    log_scales = base + math.log(2.0) * torch.rand(n, 3, generator=g)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    feats = None
    if gmap.features is not None:
        src = gmap.features[torch.randint(0, len(gmap), (n,), generator=g)].float()
        feats = src + (0.3 / math.sqrt(src.shape[1])) * torch.randn(src.shape, generator=g)
    floaters = GaussianMap(
        means=means.to(f32), quats=quats, log_scales=log_scales.to(f32),
        opacity_logits=(torch.rand(n, 1, generator=g) * 3 - 3),  # opacity 0.05–0.5
        sh_dc=rgb_to_sh(torch.rand(n, 3, generator=g)),
        sh_rest=torch.zeros(n, gmap.sh_rest.shape[1], 3),
        features=feats, source="floaters", encoder=gmap.encoder,
    )
    return replace(GaussianMap.concat([gmap, floaters]), source=gmap.source)


def make_registration_pair(cfg: PairConfig = PairConfig()) -> RegistrationPair:
    """Two independently sampled, overlapping crops of one scene, moved into unrelated random frames."""
    if not 0.0 <= cfg.overlap <= 1.0:
        raise ValueError(f"overlap must be in [0, 1], got {cfg.overlap}")
    layout = make_layout(cfg.scene)
    g = torch.Generator().manual_seed(cfg.seed * 7919 + 17)
    half = cfg.scene.floor_size / 2
    angle = 2 * math.pi * float(torch.rand(1, generator=g))
    u = torch.tensor([math.cos(angle), math.sin(angle), 0.0], dtype=torch.float64)
    width = 2 * half * (abs(u[0].item()) + abs(u[1].item()))
    keep = width * (1 + cfg.overlap) / 2  # each crop's width along u
    lo_cut, hi_cut = width / 2 - keep, -width / 2 + keep  # the shared band
    if cfg.overlap == 0:
        gap = 2 * max(o.size for o in layout.objects)
        lo_cut, hi_cut = gap / 2, -gap / 2

    def crop(density: float, side: int, tag: str) -> tuple[GaussianMap, Tensor]:
        pts, nrm, rgb, sp, feat = sample_surfaces(layout, int(cfg.scene.n_gaussians * density), g)
        if cfg.jitter > 0:
            pts = pts + cfg.jitter * sp[:, None] * torch.randn(pts.shape, generator=g, dtype=pts.dtype)
        proj = pts @ u
        inside = proj <= hi_cut if side < 0 else proj >= lo_cut
        gm = gaussians_from_surfaces(pts[inside], nrm[inside], rgb[inside], sp[inside], feat[inside], cfg.scene, g,
                                     f"synthetic(seed={cfg.scene.seed}, {tag})")
        in_band = (proj[inside] >= lo_cut) & (proj[inside] <= hi_cut)
        lo, hi = gm.means.double().amin(0), gm.means.double().amax(0)
        lo, hi = lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)
        hi[2] = max(hi[2].item(), 1.5)
        with_floaters = _add_floaters(gm, cfg.floaters, lo, hi, g)
        band = torch.cat((in_band, torch.zeros(len(with_floaters) - len(gm), dtype=torch.bool)))
        return with_floaters, band

    source_scene, band = crop(cfg.source_density, -1, "source crop")
    target_scene, _ = crop(1.0, +1, "target crop")
    size = cfg.scene.floor_size
    T_source_scene = Sim3.random(g, scale_range=cfg.scale_range, max_translation=cfg.max_translation * size)
    T_target_scene = Sim3.random(g, scale_range=(1.0, 1.0), max_translation=cfg.max_translation * size)
    return RegistrationPair(
        source=source_scene.transformed(T_source_scene),
        target=target_scene.transformed(T_target_scene),
        T_target_source=T_target_scene @ T_source_scene.inverse(),
        source_in_overlap=band,
        T_target_scene=T_target_scene,
    )


def scene_reference(cfg: PairConfig, pair: RegistrationPair, density: float = 2.0) -> GaussianMap:
    """The whole scene of a pair, uncropped, crisp and without floaters, at `density` times the target's
    Gaussian density, in the target's frame: what a fused map of the pair should look like."""
    layout = make_layout(cfg.scene)
    g = torch.Generator().manual_seed(cfg.seed * 7919 + 23)
    pts, nrm, rgb, sp, feat = sample_surfaces(layout, int(cfg.scene.n_gaussians * density), g)
    gm = gaussians_from_surfaces(pts, nrm, rgb, sp, feat, cfg.scene, g, f"synthetic(seed={cfg.scene.seed}, whole)")
    return gm.transformed(pair.T_target_scene)


def mirrored(gmap: GaussianMap) -> GaussianMap:
    """The map reflected through the plane x = its centre's x: a map of the mirror image of the place, which no
    proper Sim(3) aligns with the original (a wrong input the trust decision must refuse). Each Gaussian's
    rotation R becomes M R M (M = diag(−1, 1, 1)), whose quaternion is (w, x, −y, −z), so its covariance is
    M Σ M; view-dependent colour is left as it is."""
    c = gmap.means.double().mean(0)
    means = gmap.means.double().clone()
    means[:, 0] = 2 * c[0] - means[:, 0]
    q = gmap.quats.clone()
    q[:, 2], q[:, 3] = -q[:, 2], -q[:, 3]
    return replace(gmap, means=means.to(gmap.means.dtype), quats=q, source=f"mirrored({gmap.source})")
