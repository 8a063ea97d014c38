"""Similarity transforms, quaternions, real-SH rotation and registration metrics."""

from siren_ns.geometry.quaternions import quat_multiply, quat_to_rotmat, rotmat_to_quat
from siren_ns.geometry.sim3 import Sim3
from siren_ns.geometry.sh_rotation import rotate_sh, sh_basis, wigner_d_real

__all__ = [
    "Sim3",
    "quat_multiply",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "rotate_sh",
    "sh_basis",
    "wigner_d_real",
]
