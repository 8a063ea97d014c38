"""semantic-splatfacto: splatfacto's Gaussians trained jointly with a semantic field ψ (SIREN.md §1).

Each training step renders RGB and expected depth, back-projects a random subset of confidently
covered pixels, z·K⁻¹[u+½, v+½, 1], into world space, queries ψ there and adds
γ‖I_f − Î_f‖² − β·cos(I_f, Î_f) against the 2D encoder's features at those pixels.

ψ(μ) is baked into every checkpoint as a per-Gaussian, non-trainable float16 tensor
(`gauss_params.semantic_features`), which densification and pruning carry along like any other
Gaussian attribute. Readers get features without the field, and a model built with
`semantic_field=False` (a fused map) renders, trains and keeps its semantics from that tensor.

Runs on a CPU: no `.cuda()` calls, our rasterizer where CUDA is absent, LPIPS only when its
backbone weights are already on disk (no download at init).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Tuple, Type

import torch
from torch import Tensor
from torch.nn import Parameter

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel, SplatfactoModelConfig

from siren_ns.method.field import SemanticField
from siren_ns.render import rasterize

SEMANTIC_PARAM = "semantic_features"
"""Name of the baked per-Gaussian features in `gauss_params` (checkpoint key `_model.gauss_params.semantic_features`)."""
LPIPS_BACKBONE = "alexnet-owt-7be5be79.pth"


def lpips_weights_available() -> bool:
    """torchmetrics' LPIPS needs torchvision's AlexNet weights; true when they are in torch's hub cache."""
    return (Path(torch.hub.get_dir()) / "checkpoints" / LPIPS_BACKBONE).is_file()


def c2w_opencv_from_nerfstudio(c2w_gl: Tensor) -> Tensor:
    """nerfstudio camera-to-world [C, 3, 4] (OpenGL axes) -> camera-to-world [C, 4, 4] (OpenCV axes).

    Right-multiplying by diag(1, −1, −1, 1) negates the y and z columns; written with slices and no
    host constant, so that nothing is copied to the device.
    """
    R, t = c2w_gl[:, :3, :3], c2w_gl[:, :3, 3:4]
    top = torch.cat((R[..., :1], -R[..., 1:3], t), -1)  # [C, 3, 4]
    bottom = torch.zeros_like(top[:, :1])
    bottom[..., 3] = 1
    return torch.cat((top, bottom), 1)


def rigid_inverse(T: Tensor) -> Tensor:
    """[C, 4, 4] rigid transforms [R, t; 0, 1] -> their inverses [Rᵀ, −Rᵀt; 0, 1], in closed form
    (`torch.linalg.inv` checks for singular input on the host, which waits for the GPU)."""
    Rt = T[:, :3, :3].transpose(1, 2)
    return torch.cat((torch.cat((Rt, -Rt @ T[:, :3, 3:4]), -1), T[:, 3:4]), 1)


def viewmats_from_nerfstudio(c2w_gl: Tensor) -> Tensor:
    """nerfstudio camera-to-world [C, 3, 4] (OpenGL axes) -> world-to-camera [C, 4, 4] (OpenCV axes).

    The pose is rigid (nerfstudio's camera optimiser applies SE(3) corrections to rigid poses).
    (splatfacto's own helper is wrapped in torch.compile, which costs a C++ build on CPUs.)
    """
    return rigid_inverse(c2w_opencv_from_nerfstudio(c2w_gl))


def _normalized_grid_sample(fmap: Tensor, grid: Tensor) -> Tensor:
    """Bilinear samples of a feature map, renormalised: `siren_ns.semantics.cache.sample_features`
    with the positions already in grid_sample's normalised coordinates (so that no host-side
    constant is copied to the device, a sync, on every step).

    fmap: [h, w, D] covering the image; grid: [P, 2] (x, y) in [−1, 1] (align_corners=False,
    border padding) -> [P, D] unit length.
    """
    src = fmap.permute(2, 0, 1)[None].to(grid.dtype)
    out = torch.nn.functional.grid_sample(src, grid.view(1, 1, -1, 2), mode="bilinear", padding_mode="border",
                                          align_corners=False)
    return torch.nn.functional.normalize(out[0, :, 0].T, dim=-1)


def sample_features_at(fmap: Tensor, u: Tensor, v: Tensor, W: int, H: int) -> Tensor:
    """`siren_ns.semantics.cache.sample_features(fmap, stack((u, v), -1), (W, H))` without its
    host-side constant. fmap: [h, w, D] covering the W x H image; u, v: [P] pixel coordinates
    (pixel (i, j)'s centre is (i + 0.5, j + 0.5)) -> [P, D] unit length."""
    return _normalized_grid_sample(fmap, torch.stack((u * (2.0 / W) - 1.0, v * (2.0 / H) - 1.0), -1))


def semantic_loss_terms(psi: torch.nn.Module, points: Tensor, target: Tensor, weight: Tensor, l2_weight: float,
                        cos_weight: float) -> Tuple[Tensor, Tensor]:
    """γ‖I_f − Î_f‖² and −β·cos(I_f, Î_f), each a weighted mean over the samples (0 when all weights are 0).

    psi: the field; points: [P, 3] world; target: [P, D] unit; weight: [P] (0 or 1) -> two scalars.
    """
    pred = psi(points)
    denom = weight.sum().clamp_min(1.0)
    l2 = ((pred - target).pow(2).sum(-1) * weight).sum() / denom
    cos = (torch.nn.functional.cosine_similarity(pred, target, dim=-1) * weight).sum() / denom
    return l2_weight * l2, -cos_weight * cos


class SemanticLoss(torch.nn.Module):
    """`semantic_loss_terms` as a module returning one [2] tensor: the unit captured as a CUDA graph
    (its parameters are the field's)."""

    def __init__(self, psi: torch.nn.Module, l2_weight: float, cos_weight: float):
        super().__init__()
        self.psi, self.l2_weight, self.cos_weight = psi, l2_weight, cos_weight

    def forward(self, points: Tensor, target: Tensor, weight: Tensor) -> Tensor:
        """points [P, 3], target [P, D], weight [P] -> [2] (γ·l2, −β·cos)"""
        return torch.stack(semantic_loss_terms(self.psi, points, target, weight, self.l2_weight, self.cos_weight))


@contextlib.contextmanager
def _no_lpips_download():
    """Make splatfacto's populate_modules build no LPIPS metric when its weights would need a download."""
    if lpips_weights_available():
        yield
        return
    import torchmetrics.image.lpip as lpip_module

    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = lambda *args, **kwargs: None
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original


@dataclass
class SemanticSplatfactoModelConfig(SplatfactoModelConfig):
    """splatfacto plus a hash-grid semantic field trained on 2D encoder features."""

    _target: Type = field(default_factory=lambda: SemanticSplatfactoModel)
    semantic_field: bool = True
    """Train a semantic field ψ. False: the map only carries baked per-Gaussian features (fused maps)."""
    feature_dim: int = 0
    """Feature width D; 0 takes the width of the datamanager's encoder."""
    encoder: str = ""
    """Name of the encoder whose features the map carries; empty takes the datamanager's."""
    semantic_pixels: int = 4096
    """Pixels back-projected per training step for the semantic loss."""
    semantic_min_alpha: float = 0.5
    """Pixels whose accumulated opacity is below this are not back-projected."""
    semantic_l2_weight: float = 1.0
    """γ: weight of the squared feature error ‖I_f − Î_f‖²."""
    semantic_cos_weight: float = 0.5
    """β: weight of the (negated) cosine similarity between target and predicted features."""
    semantic_every: int = 1
    """Apply the semantic loss every this many steps (>1 trades field fitting for speed)."""
    semantic_moves_geometry: bool = False
    """Let the semantic loss's gradient reach the Gaussians through the back-projected depth."""
    field_implementation: str = "auto"
    """Semantic field: 'auto' (tinycudann when importable on CUDA, else 'torch'), 'tcnn', 'torch' (our
    vectorised hash grid) or 'nerfstudio' (nerfstudio's torch hash grid, slower; same state dict as 'torch')."""
    semantic_cuda_graph: bool = True
    """On CUDA, replay the semantic field and loss (forward and backward) as CUDA graphs when the loss
    does not move the geometry: the same arithmetic in two launches instead of dozens. Falls back to
    eager if capture fails. Measured on an H200 (scripts/device_semantic_speed.sh): 11.1 vs 12.7 ms a
    step, about 100 MiB more peak memory; tests/test_gpu_parity.py checks it against eager."""
    hash_levels: int = 16
    """Hash-grid levels."""
    hash_min_res: int = 16
    """Coarsest hash-grid resolution."""
    hash_max_res: int = 1024
    """Finest hash-grid resolution."""
    hash_log2_size: int = 17
    """log2 of the hash table size per level. 17 (the table, its gradient and Adam state: 64 MiB) against 19
    (256 MiB): peak training memory 1.74x splatfacto's instead of 2.66x on the fox capture (H100, 2000 steps),
    the same step time; held-out feature cosine on the CPU (fox images_8, two seeds) 0.822 / 0.829 against
    0.827 / 0.821. Raise it for scenes much larger than a room."""
    hash_features_per_level: int = 2
    """Features per hash-grid level."""
    mlp_hidden_dim: int = 128
    """Width of the MLP after the hash grid."""
    mlp_layers: int = 2
    """Layers of that MLP."""


class SemanticSplatfactoModel(SplatfactoModel):
    config: SemanticSplatfactoModelConfig

    def populate_modules(self):
        # splatfacto colours seed points with a .cuda() call: on a CPU, skip that branch and colour them here.
        seed_rgb = None
        if self.seed_points is not None and not torch.cuda.is_available() and len(self.seed_points[1]) > 0:
            seed_rgb = self.seed_points[1]
            self.seed_points = (self.seed_points[0], self.seed_points[1][:0])
        with _no_lpips_download():
            super().populate_modules()
        if seed_rgb is not None:
            rgb = seed_rgb.float() / 255
            dc = RGB2SH(rgb) if self.config.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
            self.gauss_params["features_dc"] = Parameter(dc)

        meta = self.kwargs.get("metadata") or {}
        self.feature_dim = int(self.config.feature_dim or meta.get("semantic_dim") or 0)
        self.encoder_name = self.config.encoder or meta.get("semantic_encoder") or ""
        self.gauss_params[SEMANTIC_PARAM] = Parameter(
            torch.zeros(self.num_points, self.feature_dim, dtype=torch.float16), requires_grad=False
        )
        self.semantic_field: Optional[SemanticField] = None
        self._add_viewer_controls()
        # Viewing or exporting a run builds the model before its checkpoint, without the encoder:
        # then the width comes from the checkpoint (load_state_dict).
        if self.config.semantic_field and self.feature_dim > 0:
            self._build_field(self.feature_dim)

    def _build_field(self, dim: int) -> None:
        c = self.config
        self.semantic_field = SemanticField(
            self.scene_box.aabb, dim, num_levels=c.hash_levels, min_res=c.hash_min_res,
            max_res=c.hash_max_res, log2_hashmap_size=c.hash_log2_size,
            features_per_level=c.hash_features_per_level, hidden_dim=c.mlp_hidden_dim, num_layers=c.mlp_layers,
            implementation=c.field_implementation,
        ).to(self.means.device)

    # --- parameters and checkpoints -------------------------------------------------------------

    @property
    def semantic_features(self) -> Tensor:
        """[N, D] float16 baked ψ(μ)."""
        return self.gauss_params[SEMANTIC_PARAM]

    def get_param_groups(self) -> Dict[str, list]:
        if self.config.semantic_field and self.semantic_field is None:
            raise ValueError("semantic-splatfacto needs a feature width to train its field: use the semantic "
                             "datamanager (it takes the width from its encoder) or set --pipeline.model.feature-dim")
        groups = super().get_param_groups()
        groups["semantic_features"] = [self.gauss_params[SEMANTIC_PARAM]]
        if self.semantic_field is not None:
            groups["semantic_field"] = list(self.semantic_field.parameters())
        return groups

    @torch.no_grad()
    def bake_semantic_features(self) -> None:
        """ψ at every Gaussian's mean, into the baked tensor."""
        if self.semantic_field is None:
            return
        feats = self.semantic_field.query_chunked(self.means.detach())
        # In place: the optimizer and densification hold this very Parameter.
        self.gauss_params[SEMANTIC_PARAM].data = feats.to(torch.float16)

    def state_dict(self, *args, **kwargs):
        # Checkpoints must carry ψ(μ) of the Gaussians as they are now.
        if self.semantic_field is not None and self.training:
            self.bake_semantic_features()
        return super().state_dict(*args, **kwargs)

    def load_state_dict(self, state_dict, **kwargs):  # type: ignore[override]
        key = f"gauss_params.{SEMANTIC_PARAM}"
        if key in state_dict:
            self.feature_dim = state_dict[key].shape[1]
            if self.config.semantic_field and self.semantic_field is None and self.feature_dim > 0:
                self._build_field(self.feature_dim)
            self.gauss_params[SEMANTIC_PARAM] = Parameter(
                torch.zeros(state_dict[key].shape, dtype=torch.float16, device=self.device), requires_grad=False)
        result = super().load_state_dict(state_dict, **kwargs)
        # splatfacto re-creates every Gaussian parameter as trainable float32; ours is neither.
        self.gauss_params[SEMANTIC_PARAM] = Parameter(self.semantic_features.detach().to(torch.float16),
                                                      requires_grad=False)
        return result

    def step_cb(self, optimizers, step):
        super().step_cb(optimizers, step)
        # splatfacto's load_state_dict makes new Parameters after the optimizers were built (resume,
        # fine-tuning); point the optimizers, and any state they loaded, at the live ones.
        for name, opt in self.optimizers.items():
            if name not in self.gauss_params:
                continue
            live, group = self.gauss_params[name], opt.param_groups[0]
            stale = group["params"][0]
            if stale is not live:
                if stale in opt.state:
                    opt.state[live] = opt.state.pop(stale)
                group["params"] = [live]

    def step_post_backward(self, step):
        super().step_post_backward(step)
        self.gauss_params[SEMANTIC_PARAM].requires_grad_(False)  # densification re-creates it as trainable

    # --- rendering ------------------------------------------------------------------------------

    def get_outputs(self, camera: Cameras) -> Dict[str, Tensor]:
        if not isinstance(camera, Cameras):
            return {}
        if self.training:
            assert camera.shape[0] == 1, "one camera at a time"
            c2w_gl = self.camera_optimizer.apply_to_camera(camera)
        else:
            c2w_gl = camera.camera_to_worlds

        keep = None
        if self.crop_box is not None and not self.training:
            keep = self.crop_box.within(self.means).squeeze()
            if keep.sum() == 0:
                return self.get_empty_outputs(int(camera.width.item()), int(camera.height.item()), self.background_color)

        def crop(t: Tensor) -> Tensor:
            return t if keep is None else t[keep]

        scale = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / scale)
        c2w_cv = c2w_opencv_from_nerfstudio(c2w_gl)
        viewmat = rigid_inverse(c2w_cv)
        K = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        self.last_size = (H, W)
        camera.rescale_output_resolution(scale)

        sh = torch.cat((crop(self.features_dc)[:, None], crop(self.features_rest)), dim=1)
        if self.config.sh_degree > 0:
            sh_degree = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        else:
            sh, sh_degree = torch.sigmoid(sh[:, 0]), None
        if self.config.rasterize_mode not in ("classic", "antialiased"):
            raise ValueError(f"unknown rasterize_mode {self.config.rasterize_mode!r}")
        extra = None if self.training else self._viewer_channels(keep)
        out = rasterize(
            crop(self.means), crop(self.quats), torch.exp(crop(self.scales)), torch.sigmoid(crop(self.opacities)).squeeze(-1),
            sh, viewmat, K, W, H, sh_degree=sh_degree, features=extra, absgrad=self.strategy.absgrad,
            antialiased=self.config.rasterize_mode == "antialiased",
        )
        self.info = out.info
        if self.training:
            self.strategy.step_pre_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info)

        background = self._get_background_color()
        alpha = out.alpha
        rgb = torch.clamp(out.rgb + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training and camera.metadata and "cam_idx" in camera.metadata:
            rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], H, W)
        depth = torch.where(alpha > 0, out.depth, out.depth.detach().max())
        if background.shape[0] == 3 and not self.training:
            background = background.expand(H, W, 3)
        outputs = {
            "rgb": rgb.squeeze(0),
            "depth": depth.squeeze(0),
            "accumulation": alpha.squeeze(0),
            "background": background,
            "expected_depth": out.depth.squeeze(0),
            "c2w_opencv": c2w_cv[0],
            "K": K[0],
        }
        if extra is not None:
            outputs.update(self._split_viewer_channels(out.features[0]))
        return outputs

    # --- viewer: PCA colours of the features, and a text query's relevancy -----------------------

    def _current_features(self) -> Optional[Tensor]:
        """[N, D] per-Gaussian features: ψ(μ) while a field exists, the baked tensor otherwise."""
        if self.feature_dim == 0:
            return None
        if self.semantic_field is not None:
            return self.semantic_field.query_chunked(self.means.detach())
        return self.semantic_features.float()

    def _viewer_channels(self, keep: Optional[Tensor]) -> Optional[Tensor]:
        """[N', 3 or 4] per-Gaussian channels rendered beside RGB when not training."""
        from siren_ns.semantics.relevancy import fit_pca_colors, relevancy

        feats = self._current_features()
        if feats is None:
            return None
        if getattr(self, "_pca", None) is None or self._pca_n != len(feats):
            self._pca, self._pca_n = fit_pca_colors(feats), len(feats)
        chans = [self._pca(feats)]
        query = getattr(self, "_query", None)
        if query is not None:
            chans.append(relevancy(feats, query[0], query[1:])[:, None])
        out = torch.cat(chans, -1)
        return out if keep is None else out[keep]

    def _split_viewer_channels(self, feats: Tensor) -> Dict[str, Tensor]:
        out = {"semantic_pca": feats[..., :3].clamp(0, 1)}
        if feats.shape[-1] > 3:
            out["relevancy"] = feats[..., 3:4]
        return out

    def set_semantic_query(self, text: str) -> None:
        """Embed `text` (and LERF's canonical negatives) with the map's encoder; renders then include
        a `relevancy` output. An empty text clears it. Needs an encoder with a text tower (CLIP)."""
        from siren_ns.semantics import get_encoder
        from siren_ns.semantics.relevancy import CANONICAL_NEGATIVES

        if not text.strip():
            self._query = None
            return
        encoder = get_encoder(self.encoder_name)
        if not encoder.has_text:
            raise ValueError(f"encoder {self.encoder_name!r} has no text tower: text queries need 'openclip'")
        self._query = encoder.encode_text([text.strip(), *CANONICAL_NEGATIVES]).to(self.device)

    def _add_viewer_controls(self) -> None:
        """A text box in ns-viewer for semantic queries, when the encoder can embed text."""
        from nerfstudio.viewer.viewer_elements import ViewerText

        from siren_ns.semantics import encoder_has_text

        try:
            has_text = bool(self.encoder_name) and encoder_has_text(self.encoder_name)
        except ValueError:  # an encoder this installation does not know: no text box
            has_text = False
        if not has_text:
            return

        def on_change(element) -> None:
            try:
                self.set_semantic_query(element.value)
            except Exception as e:  # noqa: BLE001 - shown in the viewer's console, never fatal there
                from nerfstudio.utils.rich_utils import CONSOLE

                CONSOLE.print(f"[bold red]semantic query failed: {e}")

        self.viewer_query = ViewerText("Semantic query", "", cb_hook=on_change,
                                       hint="text to score every Gaussian against (LERF relevancy)")

    # --- semantic loss --------------------------------------------------------------------------

    def _semantic_samples(self, outputs: Dict[str, Tensor], batch: Dict, n: int, generator=None):
        """n back-projected pixels, drawn uniformly without replacement among the confidently covered
        ones (accumulated opacity above `semantic_min_alpha`), and the target features there.

        Fixed size and free of host syncs: every pixel gets a key uniform in [0, 1), plus 1 where it
        is covered; the n largest keys are n covered pixels in random order when there are that many,
        else every covered pixel and some uncovered ones, which get weight 0 (and depth 0, so that
        their points stay finite).

        -> (points [n, 3] world, targets [n, D] unit length, weights [n] 1 for covered pixels and
        0 for the rest), or None when the batch has no features. n is capped at the pixel count.
        """
        fmap = batch.get("semantic_features")
        if fmap is None:
            return None
        alpha = outputs["accumulation"][..., 0]
        H, W = alpha.shape
        covered = (alpha.detach() > self.config.semantic_min_alpha).flatten()
        key = torch.rand(H * W, device=alpha.device, generator=generator) + covered
        top, pick = torch.topk(key, min(n, H * W), sorted=False)
        valid = top >= 1
        pix = self._pixel_table(H, W, alpha.device).index_select(0, pick)  # [n, 4]: u, v, grid x, grid y
        z = torch.where(valid, outputs["expected_depth"].reshape(-1).index_select(0, pick), 0.0)
        K, c2w = outputs["K"], outputs["c2w_opencv"]
        if not self.config.semantic_moves_geometry:
            z, c2w = z.detach(), c2w.detach()
        # x = z·R·K⁻¹[u, v, 1] + t, with K⁻¹[u, v, 1] = ((u − cx)/fx, (v − cy)/fy, 1) (a pinhole K).
        xy = (pix[:, :2] - K[:2, 2]) / torch.diagonal(K)[:2]
        rays = torch.addmm(c2w[:3, 2], xy, c2w[:3, :2].T)  # R·(x, y, 1)
        points = torch.addcmul(c2w[:3, 3], rays, z[:, None])
        targets = _normalized_grid_sample(fmap.to(alpha.device), pix[:, 2:4])
        return points, targets, valid.to(alpha.dtype)

    def _pixel_table(self, H: int, W: int, device) -> Tensor:
        """[H·W, 4] per pixel, row-major: its centre (u, v) = (i + ½, j + ½) and grid_sample's
        normalised coordinates of it, (2u/W − 1, 2v/H − 1). Cached per image size and device."""
        cache = self.__dict__.setdefault("_pixel_tables", {})
        key = (H, W, str(device))
        if key not in cache:
            v, u = torch.meshgrid(torch.arange(H, device=device, dtype=torch.float32) + 0.5,
                                  torch.arange(W, device=device, dtype=torch.float32) + 0.5, indexing="ij")
            u, v = u.flatten(), v.flatten()
            cache[key] = torch.stack((u, v, u * (2.0 / W) - 1.0, v * (2.0 / H) - 1.0), -1)
        return cache[key]

    def _semantic_loss(self, points: Tensor, target: Tensor, weight: Tensor) -> Tuple[Tensor, Tensor]:
        """(γ-weighted squared error, −β-weighted cosine), each a weighted mean over the samples.

        On CUDA, when the loss does not reach the Gaussians, forward and backward replay CUDA graphs
        (`semantic_cuda_graph`): one per sample shape, captured on first use."""
        c = self.config
        if c.semantic_cuda_graph and points.is_cuda and not c.semantic_moves_geometry and torch.is_grad_enabled():
            graphed = self._graphed_semantic_loss(points, target)
            if graphed is not None:
                terms = graphed(points, target, weight).clone()  # the graph's output buffer is reused
                return terms[0], terms[1]
        return semantic_loss_terms(self.semantic_field, points, target, weight, c.semantic_l2_weight,
                                   c.semantic_cos_weight)

    def _graphed_semantic_loss(self, points: Tensor, target: Tensor):
        """The CUDA-graphed `SemanticLoss` for these shapes, or None (eager) when capture failed
        or four shapes are graphed already."""
        graphs = self.__dict__.setdefault("_semantic_graphs", {})
        key = (id(self.semantic_field), tuple(points.shape), tuple(target.shape))
        if key in graphs:
            return graphs[key]
        if len(graphs) >= 4 or self.__dict__.get("_semantic_graph_failed"):
            return None
        module = SemanticLoss(self.semantic_field, self.config.semantic_l2_weight, self.config.semantic_cos_weight)
        sample = (points.detach().clone(), target.detach().clone(), torch.ones_like(points[:, 0]))
        try:
            graphs[key] = torch.cuda.make_graphed_callables(module, sample)
        except Exception as e:  # noqa: BLE001 - a capture failure must not stop training
            from nerfstudio.utils.rich_utils import CONSOLE

            CONSOLE.print(f"[bold yellow]semantic-splatfacto: CUDA graph capture failed ({type(e).__name__}: {e}); "
                          "the semantic loss runs eagerly")
            self.__dict__["_semantic_graph_failed"] = True
            return None
        return graphs[key]

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.semantic_field is not None and self.training and self.step % self.config.semantic_every == 0:
            samples = self._semantic_samples(outputs, batch, self.config.semantic_pixels)
            if samples is not None:
                loss_dict["semantic_l2"], loss_dict["semantic_cos"] = self._semantic_loss(*samples)
        return loss_dict

    @torch.no_grad()
    def semantic_cosine(self, outputs, batch, n: int = 8192) -> Optional[float]:
        """Mean cosine between ψ at back-projected pixels and the image's features (a fixed subset)."""
        if self.semantic_field is None:
            return None
        g = torch.Generator(device=outputs["accumulation"].device).manual_seed(0)
        samples = self._semantic_samples(outputs, batch, n, generator=g)
        if samples is None:
            return None
        points, target, weight = samples
        if weight.sum() == 0:
            return None
        pred = self.semantic_field.query_chunked(points)
        cos = torch.nn.functional.cosine_similarity(pred, target, dim=-1)
        return ((cos * weight).sum() / weight.sum()).item()

    def get_image_metrics_and_images(self, outputs, batch) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        gt = self.composite_with_background(self.get_gt_img(batch["image"]), outputs["background"])
        pred = outputs["rgb"]
        gt_b, pred_b = torch.moveaxis(gt, -1, 0)[None], torch.moveaxis(pred, -1, 0)[None]
        metrics = {"psnr": float(self.psnr(gt_b, pred_b).item()), "ssim": float(self.ssim(gt_b, pred_b))}
        if self.lpips is not None:
            metrics["lpips"] = float(self.lpips(gt_b, pred_b))
        cos = self.semantic_cosine(outputs, batch)
        if cos is not None:
            metrics["semantic_cosine"] = cos
        return metrics, {"img": torch.cat((gt, pred), dim=1)}
