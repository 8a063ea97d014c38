"""Similarity transforms x ↦ s R x + t."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from siren_ns.geometry.quaternions import quat_to_rotmat


@dataclass(frozen=True)
class Sim3:
    """A similarity transform. Name instances by frames: `T_target_source` maps source to target.

    s: scalar scale (> 0), R: [3, 3] rotation, t: [3] translation (float64 tensors on CPU).
    """

    s: float
    R: Tensor
    t: Tensor

    def __post_init__(self) -> None:
        R = torch.as_tensor(self.R, dtype=torch.float64).detach().cpu().reshape(3, 3)
        t = torch.as_tensor(self.t, dtype=torch.float64).detach().cpu().reshape(3)
        s = float(self.s)
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"Sim3 scale must be finite and positive, got {s}")
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @staticmethod
    def identity() -> "Sim3":
        return Sim3(1.0, torch.eye(3), torch.zeros(3))

    @staticmethod
    def translation(t: Tensor) -> "Sim3":
        """x ↦ x + t."""
        return Sim3(1.0, torch.eye(3), t)

    @staticmethod
    def from_matrix(T: Tensor) -> "Sim3":
        """From a 4x4 matrix [[sR, t], [0, 1]]."""
        T = torch.as_tensor(T, dtype=torch.float64)
        if T.shape != (4, 4):
            raise ValueError(f"expected a 4x4 matrix, got shape {tuple(T.shape)}")
        A = T[:3, :3]
        s = torch.linalg.det(A).abs().pow(1 / 3).item()
        return Sim3(s, A / s, T[:3, 3])

    @staticmethod
    def random(generator: torch.Generator, scale_range=(0.2, 5.0), max_translation: float = 10.0) -> "Sim3":
        """A random transform: uniform rotation, log-uniform scale, uniform translation in a cube."""
        q = torch.randn(4, generator=generator, dtype=torch.float64)
        lo, hi = math.log(scale_range[0]), math.log(scale_range[1])
        s = math.exp(lo + (hi - lo) * torch.rand(1, generator=generator, dtype=torch.float64).item())
        t = (torch.rand(3, generator=generator, dtype=torch.float64) * 2 - 1) * max_translation
        return Sim3(s, quat_to_rotmat(q), t)

    def matrix(self) -> Tensor:
        """[4, 4] float64."""
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3] = self.s * self.R
        T[:3, 3] = self.t
        return T

    def __matmul__(self, other: "Sim3") -> "Sim3":
        """Composition: (A @ B)(x) = A(B(x)), so T_c_a = T_c_b @ T_b_a."""
        return Sim3(self.s * other.s, self.R @ other.R, self.s * (self.R @ other.t) + self.t)

    def inverse(self) -> "Sim3":
        Rt = self.R.T
        return Sim3(1.0 / self.s, Rt, -(Rt @ self.t) / self.s)

    def apply(self, points: Tensor) -> Tensor:
        """points: [..., 3] -> [..., 3], in the dtype and device of `points`."""
        R = self.R.to(points)
        t = self.t.to(points)
        return self.s * points @ R.T + t

    def apply_to_poses(self, c2w: Tensor) -> Tensor:
        """Camera-to-world poses carried along with the scene: the image each camera sees is unchanged.

        c2w: [..., 3, 4] or [..., 4, 4] -> same shape. Rotation R R_c, centre s R c + t.
        """
        out = c2w.clone()
        R = self.R.to(c2w)
        out[..., :3, :3] = R @ c2w[..., :3, :3]
        out[..., :3, 3] = self.apply(c2w[..., :3, 3])
        return out

    def to_dict(self) -> dict:
        return {
            "scale": self.s,
            "rotation": self.R.tolist(),
            "translation": self.t.tolist(),
            "matrix": self.matrix().tolist(),
        }

    @staticmethod
    def from_dict(d: dict) -> "Sim3":
        return Sim3(d["scale"], torch.tensor(d["rotation"], dtype=torch.float64),
                    torch.tensor(d["translation"], dtype=torch.float64))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @staticmethod
    def from_json(text: str) -> "Sim3":
        return Sim3.from_dict(json.loads(text))
