"""GaussianMap: the one container for a map's tensors, used by every stage."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import torch
from torch import Tensor

from siren_ns.geometry.quaternions import quat_multiply, rotmat_to_quat
from siren_ns.geometry.sh_rotation import rotate_sh
from siren_ns.geometry.sim3 import Sim3

SH_REST_SIZES = {0: 0, 1: 3, 2: 8, 3: 15}
"""Higher-band SH coefficients per colour channel for each degree."""


def robust_box(points: Tensor, percentile: float = 2.0) -> tuple[Tensor, Tensor]:
    """Per-axis [percentile, 100 - percentile] box of points [N, 3], so that outliers (floaters) do not
    inflate it. -> (lo [3], hi [3]) float64 on the CPU"""
    m = torch.as_tensor(points).detach().to(torch.float64).cpu().reshape(-1, 3)
    if len(m) == 0:
        raise ValueError("robust_box of an empty point set")
    q = torch.tensor([percentile / 100, 1 - percentile / 100], dtype=torch.float64)
    if len(m) > 1_000_000:  # torch.quantile's input limit; a subsample is plenty for a box
        m = m[torch.randperm(len(m), generator=torch.Generator().manual_seed(0))[:1_000_000]]
    lo_hi = torch.quantile(m, q, dim=0)
    return lo_hi[0], lo_hi[1]


def sh_degree_of(num_rest: int) -> int:
    """SH degree of a [N, num_rest, 3] `sh_rest`; ValueError when it matches no degree."""
    for degree, k in SH_REST_SIZES.items():
        if k == num_rest:
            return degree
    raise ValueError(f"{num_rest} higher-band SH coefficients per channel match no SH degree (0, 3, 8 or 15 expected)")


@dataclass
class GaussianMap:
    """A Gaussian splat map, in splatfacto's parameterisation.

    All tensors share one device and N; features (if any) are stored as float16.
    """

    means: Tensor
    """[N, 3] centres."""
    quats: Tensor
    """[N, 4] rotations, wxyz, not necessarily normalised (as splatfacto stores them)."""
    log_scales: Tensor
    """[N, 3] log of the standard deviations along the Gaussian's axes."""
    opacity_logits: Tensor
    """[N, 1] logit of opacity."""
    sh_dc: Tensor
    """[N, 3] degree-0 SH coefficient per colour channel."""
    sh_rest: Tensor
    """[N, K, 3] higher-band SH coefficients, K in {0, 3, 8, 15}."""
    features: Optional[Tensor] = None
    """[N, D] per-Gaussian semantic features (float16), or None."""
    source: str = ""
    """Where the map came from (a path, or a generator's name)."""
    encoder: Optional[str] = None
    """Name of the 2D encoder whose features `features` holds."""
    extra: dict = field(default_factory=dict)
    """Free-form metadata (e.g. a run's dataparser transform); carried along, never interpreted here."""

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        shapes = {
            "means": (self.means, (n, 3)),
            "quats": (self.quats, (n, 4)),
            "log_scales": (self.log_scales, (n, 3)),
            "opacity_logits": (self.opacity_logits, (n, 1)),
            "sh_dc": (self.sh_dc, (n, 3)),
        }
        for name, (t, want) in shapes.items():
            if tuple(t.shape) != want:
                raise ValueError(f"GaussianMap.{name} has shape {tuple(t.shape)}, expected {want}")
        if self.sh_rest.dim() != 3 or self.sh_rest.shape[0] != n or self.sh_rest.shape[2] != 3:
            raise ValueError(f"GaussianMap.sh_rest has shape {tuple(self.sh_rest.shape)}, expected ({n}, K, 3)")
        sh_degree_of(self.sh_rest.shape[1])
        if self.features is not None:
            if self.features.dim() != 2 or self.features.shape[0] != n:
                raise ValueError(f"GaussianMap.features has shape {tuple(self.features.shape)}, expected ({n}, D)")
            if self.features.dtype != torch.float16:
                self.features = self.features.to(torch.float16)

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.sh_rest.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def scales(self) -> Tensor:
        """[N, 3] standard deviations."""
        return self.log_scales.exp()

    @property
    def opacities(self) -> Tensor:
        """[N] opacity in (0, 1)."""
        return torch.sigmoid(self.opacity_logits).squeeze(-1)

    @property
    def sh(self) -> Tensor:
        """[N, (degree+1)**2, 3] all SH coefficients, dc first (gsplat's `colors` layout)."""
        return torch.cat((self.sh_dc[:, None], self.sh_rest), dim=1)

    def _tensor_fields(self) -> dict:
        return {
            "means": self.means,
            "quats": self.quats,
            "log_scales": self.log_scales,
            "opacity_logits": self.opacity_logits,
            "sh_dc": self.sh_dc,
            "sh_rest": self.sh_rest,
            "features": self.features,
        }

    def _map(self, fn) -> "GaussianMap":
        return replace(self, **{k: (None if v is None else fn(v)) for k, v in self._tensor_fields().items()})

    def select(self, index: Tensor) -> "GaussianMap":
        """Subset by boolean mask [N] or integer indices [M]."""
        return self._map(lambda t: t[index])

    def to(self, device) -> "GaussianMap":
        return self._map(lambda t: t.to(device))

    def detach(self) -> "GaussianMap":
        return self._map(lambda t: t.detach())

    def without_features(self) -> "GaussianMap":
        return replace(self, features=None, encoder=None)

    def for_depth_renders(self) -> "GaussianMap":
        """Without what a depth render does not read: features and the SH bands above the first."""
        return replace(self.without_features(), sh_rest=self.sh_rest[:, :0])

    def finite_mask(self) -> Tensor:
        """[N] bool: every parameter of the Gaussian is finite."""
        ok = torch.ones(len(self), dtype=torch.bool, device=self.device)
        for name, t in self._tensor_fields().items():
            if t is not None:
                ok &= torch.isfinite(t.float()).flatten(1).all(-1)  # every field is [N, ...]: 0 rows too
        return ok

    @staticmethod
    def concat(maps: Sequence["GaussianMap"]) -> "GaussianMap":
        """Concatenate maps; lower SH degrees are zero-padded to the highest.

        Features are kept when every map has them with the same width and encoder.
        """
        if not maps:
            raise ValueError("concat needs at least one map")
        k = max(m.sh_rest.shape[1] for m in maps)
        rest = []
        for m in maps:
            pad = m.sh_rest.new_zeros((len(m), k - m.sh_rest.shape[1], 3))
            rest.append(torch.cat((m.sh_rest, pad), dim=1))
        feats = None
        if all(m.features is not None for m in maps):
            widths = {m.features.shape[1] for m in maps}
            encoders = {m.encoder for m in maps}
            if len(widths) > 1 or len(encoders) > 1:
                raise ValueError(f"cannot concatenate features of different encoders/widths: {encoders}, {widths}")
            feats = torch.cat([m.features for m in maps])
        elif any(m.features is not None for m in maps):
            raise ValueError("cannot concatenate maps where only some carry features")
        return GaussianMap(
            means=torch.cat([m.means for m in maps]),
            quats=torch.cat([m.quats for m in maps]),
            log_scales=torch.cat([m.log_scales for m in maps]),
            opacity_logits=torch.cat([m.opacity_logits for m in maps]),
            sh_dc=torch.cat([m.sh_dc for m in maps]),
            sh_rest=torch.cat(rest),
            features=feats,
            source=" + ".join(m.source for m in maps),
            encoder=maps[0].encoder if feats is not None else None,
        )

    def robust_box(self, percentile: float = 2.0) -> tuple[Tensor, Tensor]:
        """`robust_box` of the means. -> (lo [3], hi [3])"""
        if len(self) == 0:
            raise ValueError("robust_box of an empty map")
        return robust_box(self.means, percentile)

    def robust_extent(self, percentile: float = 2.0) -> float:
        """Diagonal length of `robust_box`."""
        lo, hi = self.robust_box(percentile)
        return (hi - lo).norm().item()

    def centred(self) -> tuple["GaussianMap", Tensor]:
        """The map moved so that its robust box's centre is the origin, and that centre ([3] float64). Float32
        positions far from the origin (a georeferenced map) keep too little precision for renders and closed
        forms computed from them; moved near it, what precision they have is kept."""
        lo, hi = self.robust_box()
        c = (lo + hi) / 2
        return replace(self, means=(self.means.double() - c.to(self.means.device)).to(self.means.dtype)), c

    def transformed(self, T: Sim3) -> "GaussianMap":
        """The map expressed in another frame: means s R μ + t, quats q_R ⊗ q, log-scales + log s,
        SH bands 1–3 rotated by R; opacity, dc and features unchanged."""
        R = T.R.to(device=self.device)
        q_R = rotmat_to_quat(R).to(self.quats)
        return replace(
            self,
            means=T.apply(self.means),
            quats=quat_multiply(q_R.expand_as(self.quats), self.quats),
            log_scales=self.log_scales + torch.log(torch.tensor(T.s, dtype=self.log_scales.dtype)),
            opacity_logits=self.opacity_logits.clone(),
            sh_dc=self.sh_dc.clone(),
            sh_rest=rotate_sh(self.sh_rest, R),
            features=None if self.features is None else self.features.clone(),
        )
