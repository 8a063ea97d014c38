""".splat files (antimatter15's web viewer format; many capture apps and converters write it), read into the
INRIA 3DGS columns.

No header: 32 bytes per splat, little-endian — position float32 x 3, scale float32 x 3 (linear, not log),
colour uint8 r g b a (a = opacity after the sigmoid), rotation uint8 x 4 in rot_0..3 order (w x y z), each
q * 128 + 128. No SH bands above 0, no features.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sh_rotation import SH_C0
from siren_ns.io.errors import MapReadError
from siren_ns.io.ply import gaussian_map_from_columns

RECORD = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])


def read_splat(path, drop_invalid: bool = False) -> GaussianMap:
    """Read a .splat file into a GaussianMap (float32, CPU); non-finite Gaussians as in `read_ply`."""
    path = Path(path)
    return gaussian_map_from_columns(_columns(path), [], path, drop_invalid)


def _columns(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise MapReadError(path, "file does not exist")
    raw = path.read_bytes()
    if len(raw) == 0 or len(raw) % RECORD.itemsize:
        raise MapReadError(path, f"not a .splat file: {len(raw)} bytes is not a positive multiple of the "
                                 f"{RECORD.itemsize}-byte splat record")
    rec = np.frombuffer(raw, dtype=RECORD)
    cols: dict[str, np.ndarray] = {}
    for i, axis in enumerate("xyz"):
        cols[axis] = rec["position"][:, i]
    with np.errstate(divide="ignore"):
        scales = np.log(rec["scale"].astype(np.float64))  # a zero scale becomes -inf: refused as non-finite
    for i in range(3):
        cols[f"scale_{i}"] = scales[:, i]
        cols[f"f_dc_{i}"] = (rec["rgba"][:, i] / 255.0 - 0.5) / SH_C0
    alpha = np.clip(rec["rgba"][:, 3] / 255.0, 0.5 / 255, 1 - 0.5 / 255)
    cols["opacity"] = np.log(alpha / (1 - alpha))
    q = rec["rot"].astype(np.float64) / 128.0 - 1.0
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0, 0.0]))
    for i in range(4):
        cols[f"rot_{i}"] = q[:, i]
    return cols
