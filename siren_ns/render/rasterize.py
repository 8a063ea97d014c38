"""One rasterization entry point: gsplat on CUDA, our pure-torch compositing elsewhere."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import torch
from torch import Tensor

from siren_ns.render import cpu
from siren_ns.render.views_in_parallel import MIN_PIXELS, map_views

Backend = Literal["auto", "gsplat", "torch"]


@dataclass
class RenderOutput:
    rgb: Optional[Tensor]
    """[C, H, W, 3] colour composited over `backgrounds` (black when None); None for a depth-only render."""
    depth: Tensor
    """[C, H, W, 1] expected camera-z depth Σwz / Σw (0 where nothing was hit)."""
    alpha: Tensor
    """[C, H, W, 1] accumulated opacity."""
    features: Optional[Tensor]
    """[C, H, W, D] composited features Σ w f (not normalised), when features were given."""
    info: dict
    """gsplat-style metadata that splatfacto's densification strategy reads: means2d [C, N, 2]
    (its .grad, and .absgrad when asked, after backward), radii [C, N] int32, depths, conics,
    width, height, n_cameras, tile_size, gaussian_ids (None: unpacked)."""


def _sh_colors(means: Tensor, sh: Tensor, sh_degree: Optional[int], viewmats: Tensor) -> Tensor:
    """[C, N, 3] view-dependent colours, gsplat's convention (SH + 0.5, clamped at 0); sh itself, [N, 3] plain
    RGB, when sh_degree is None."""
    if sh_degree is None:
        return sh[None].expand(viewmats.shape[0], -1, -1)
    campos = torch.linalg.inv(viewmats)[:, :3, 3]
    dirs = means[None] - campos[:, None]
    shs = sh.expand(viewmats.shape[0], -1, -1, -1)
    if means.is_cuda:
        from gsplat import spherical_harmonics

        colors = spherical_harmonics(sh_degree, dirs, shs)
    else:
        from gsplat.cuda._torch_impl import _spherical_harmonics

        colors = _spherical_harmonics(sh_degree, dirs, shs)
    return torch.clamp_min(colors + 0.5, 0.0)


def _project(means, quats, scales, viewmats, Ks, width, height, eps2d, near_plane, far_plane, compensations=False):
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    return _fully_fused_projection(means, covars, viewmats, Ks, width, height, eps2d, near_plane, far_plane, compensations)


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    sh: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    sh_degree: Optional[int] = None,
    features: Optional[Tensor] = None,
    backgrounds: Optional[Tensor] = None,
    absgrad: bool = False,
    antialiased: bool = False,
    eps2d: float = 0.3,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    backend: Backend = "auto",
    depth_only: bool = False,
) -> RenderOutput:
    """Render Gaussians into C pinhole cameras (OpenCV axes).

    means: [N, 3]; quats: [N, 4] wxyz (normalised inside); scales: [N, 3] (not log);
    opacities: [N] in (0, 1); sh: [N, K, 3] SH coefficients (dc first), or [N, 3] plain RGB when
    sh_degree is None; viewmats: [C, 4, 4] world-to-camera; Ks: [C, 3, 3];
    features: optional [N, D] channels composited like colour; backgrounds: optional [C, 3].
    antialiased: scale opacities by the blur's density compensation (gsplat's "antialiased" mode).
    backend: "gsplat" (CUDA kernels), "torch" (pure torch, any device), "auto" (gsplat on CUDA).
    depth_only: only depth and alpha (rgb None; no SH evaluated, one channel composited: the depth checks').
    """
    if depth_only and (features is not None or backgrounds is not None):
        raise ValueError("a depth-only render takes no features and no backgrounds")
    if backend == "auto":
        backend = "gsplat" if means.is_cuda else "torch"
    C = viewmats.shape[0]
    N = means.shape[0]
    quats = torch.nn.functional.normalize(quats, dim=-1)
    if sh_degree is None:
        if sh.dim() != 2 or sh.shape[-1] != 3:
            raise ValueError(f"with sh_degree=None, sh must be [N, 3] RGB; got {tuple(sh.shape)}")
    elif sh.dim() != 3 or sh.shape[1] < (sh_degree + 1) ** 2:
        raise ValueError(f"sh of shape {tuple(sh.shape)} holds fewer than {(sh_degree + 1) ** 2} coefficients")

    if backend == "gsplat":
        return _rasterize_gsplat(
            means, quats, scales, opacities, sh, viewmats, Ks, width, height, sh_degree, features, backgrounds,
            absgrad, antialiased, eps2d, near_plane, far_plane, depth_only,
        )
    if backend != "torch":
        raise ValueError(f"unknown backend {backend!r}: expected 'auto', 'gsplat' or 'torch'")

    radii, means2d, depths, conics, comp = _project(
        means, quats, scales, viewmats, Ks, width, height, eps2d, near_plane, far_plane, antialiased
    )
    cam_opacities = opacities.expand(C, -1) * comp if antialiased else opacities.expand(C, -1)
    colors = None if depth_only else _sh_colors(means, sh, sh_degree, viewmats)
    absgrad_buf = None
    if absgrad and means2d.requires_grad:
        absgrad_buf = torch.zeros_like(means2d, requires_grad=False)
        means2d.absgrad = absgrad_buf

    def one_view(c: int) -> tuple[Tensor, Tensor]:
        chans = [depths[c, :, None]] if depth_only else [colors[c], depths[c, :, None]]
        if features is not None:
            chans.append(features.to(means.dtype))
        return cpu.composite(
            means2d[c], conics[c], cam_opacities[c], torch.cat(chans, -1), depths[c], radii[c], width, height,
            means2d_absgrad=None if absgrad_buf is None else absgrad_buf[c],
        )

    rgbs, depth_imgs, alphas, feats = [], [], [], []
    big = width * height >= MIN_PIXELS
    for c, (img, acc) in enumerate(map_views(one_view, range(C), means.device) if big else map(one_view, range(C))):
        d = 0 if depth_only else 3  # the depth channel
        if not depth_only:
            rgb = img[..., :3]
            if backgrounds is not None:
                rgb = rgb + (1 - acc) * backgrounds[c]
            rgbs.append(rgb)
        depth_imgs.append(img[..., d:d + 1] / acc.clamp_min(1e-10))
        alphas.append(acc)
        if features is not None:
            feats.append(img[..., d + 1:])
    info = {
        "means2d": means2d,
        "radii": radii,
        "depths": depths,
        "conics": conics,
        "opacities": cam_opacities,
        "width": width,
        "height": height,
        "n_cameras": C,
        "tile_size": cpu.TILE_SIZE,
        "gaussian_ids": None,
        "camera_ids": None,
    }
    return RenderOutput(
        rgb=None if depth_only else torch.stack(rgbs),
        depth=torch.stack(depth_imgs),
        alpha=torch.stack(alphas),
        features=torch.stack(feats) if features is not None else None,
        info=info,
    )


@dataclass
class BlendWeights:
    """One camera's (Gaussian, pixel) pairs with a blending weight w = α T > 0, as the torch path composites them."""

    gaussian: Tensor
    """[P] index of the Gaussian."""
    pixel: Tensor
    """[P] pixel index y * width + x."""
    weight: Tensor
    """[P] its blending weight."""
    colors: Tensor
    """[N, 3] the Gaussians' colours seen from this camera (SH evaluated), for compositing the RGB."""

    def composite(self, values: Tensor, n_pixels: int) -> Tensor:
        """Σ over a pixel's pairs of w · values[gaussian]: values [N, D] -> [n_pixels, D]."""
        out = values.new_zeros(n_pixels, values.shape[-1])
        return out.index_add_(0, self.pixel, self.weight[:, None] * values.index_select(0, self.gaussian))

    def splat_back(self, image_values: Tensor, n_gaussians: int) -> Tensor:
        """Σ over a Gaussian's pairs of w · image_values[pixel]: [n_pixels, D] -> [N, D] (the gradient of
        Σ_p <image_values(p), composited(p)> with respect to per-Gaussian channels)."""
        out = image_values.new_zeros(n_gaussians, image_values.shape[-1])
        return out.index_add_(0, self.gaussian, self.weight[:, None] * image_values.index_select(0, self.pixel))


@torch.no_grad()
def blend_weights(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor, viewmat: Tensor,
                  K: Tensor, width: int, height: int, sh_degree: Optional[int] = None, eps2d: float = 0.3,
                  near_plane: float = 0.01, far_plane: float = 1e10) -> BlendWeights:
    """The torch path's blending weights for one camera (viewmat [4, 4], K [3, 3]; the rest as `rasterize`), with
    no compositing and no autograd: what a backward pass through a feature render would give, for less."""
    quats = torch.nn.functional.normalize(quats, dim=-1)
    radii, means2d, depths, conics, _ = _project(means, quats, scales, viewmat[None], K[None], width, height, eps2d,
                                                 near_plane, far_plane)
    g, pix, w = cpu.blend_weights(means2d[0], conics[0], opacities, depths[0], radii[0], width, height)
    return BlendWeights(g, pix, w, _sh_colors(means, sh, sh_degree, viewmat[None])[0])


def _rasterize_gsplat(
    means, quats, scales, opacities, sh, viewmats, Ks, width, height, sh_degree, features, backgrounds,
    absgrad, antialiased, eps2d, near_plane, far_plane, depth_only=False,
) -> RenderOutput:
    from gsplat import rasterization

    D = 0 if features is None else features.shape[-1]
    if depth_only:  # gsplat composites the depths in their place
        colors, deg = opacities[:, None], None
    elif features is None:
        colors, deg = sh, sh_degree
    else:
        # Colours must be precomputed to ride along with extra channels.
        colors = torch.cat((_sh_colors(means, sh, sh_degree, viewmats), features.to(means.dtype)[None].expand(len(viewmats), -1, -1)), -1)
        deg = None
    bg = None
    if backgrounds is not None:
        bg = torch.cat((backgrounds, backgrounds.new_zeros(backgrounds.shape[0], D)), -1) if D else backgrounds
    render, alpha, info = rasterization(
        means, quats, scales, opacities, colors, viewmats, Ks, width, height,
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, sh_degree=deg, packed=False,
        absgrad=absgrad, backgrounds=bg, render_mode="ED" if depth_only else "RGB+ED",
        rasterize_mode="antialiased" if antialiased else "classic",
    )
    return RenderOutput(
        rgb=None if depth_only else render[..., :3],
        depth=render[..., -1:],
        alpha=alpha,
        features=render[..., 3 : 3 + D] if D else None,
        info=info,
    )


def render_map(gmap, cameras, features: bool = False, backgrounds: Optional[Tensor] = None, backend: Backend = "auto",
               depth_only: bool = False) -> RenderOutput:
    """Render a GaussianMap into PinholeCameras (convenience wrapper over `rasterize`)."""
    cams = cameras.to(gmap.device)
    feats = gmap.features.float() if (features and gmap.features is not None) else None
    return rasterize(
        gmap.means, gmap.quats, gmap.scales, gmap.opacities, gmap.sh, cams.viewmats, cams.K,
        cams.width, cams.height, sh_degree=gmap.sh_degree, features=feats, backgrounds=backgrounds, backend=backend,
        depth_only=depth_only,
    )
