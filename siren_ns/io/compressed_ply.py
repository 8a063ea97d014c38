"""PlayCanvas's compressed .ply (SuperSplat and splat-transform write it), decoded to the INRIA columns.

Layout (the format's published description): an element `chunk` with one row per 256 splats holding the
bounds min_/max_{x,y,z} of their positions, min_/max_scale_{x,y,z} of their log scales and, optionally,
min_/max_{r,g,b} of their colours; an element `vertex` of uint32 packed_position and packed_scale (11-10-11
bits of x, y, z between the chunk's bounds), packed_rotation (2 bits: which quaternion component, in rot_0..3
order, is the largest; then the other three in order, 10 bits each, spanning ±1/√2) and packed_color
(8 bits each of r, g, b between the chunk's colour bounds, or 0..1 without them, and of the opacity after
the sigmoid); and optionally an element `sh` of uint8 f_rest_* spanning [-4, 4].
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from siren_ns.geometry.sh_rotation import SH_C0
from siren_ns.io.errors import MapReadError

CHUNK = 256
"""Splats per chunk row."""
_PACKED = ("packed_position", "packed_rotation", "packed_scale", "packed_color")
_BOUNDS = tuple(f"{m}_{a}" for m in ("min", "max") for a in ("x", "y", "z")) + tuple(
    f"{m}_scale_{a}" for m in ("min", "max") for a in ("x", "y", "z"))
_COLOUR_BOUNDS = tuple(f"{m}_{c}" for m in ("min", "max") for c in ("r", "g", "b"))


def is_compressed(elements: dict[str, dict]) -> bool:
    """Whether a PLY file's elements (`ply._read_elements`) are the compressed layout."""
    return "chunk" in elements and all(p in elements["vertex"] for p in _PACKED)


def _unorm(v: np.ndarray, shift: int, bits: int) -> np.ndarray:
    return ((v >> shift) & ((1 << bits) - 1)).astype(np.float64) / ((1 << bits) - 1)


def decompress(elements: dict[str, dict], path: Path) -> dict[str, np.ndarray]:
    """The INRIA 3DGS columns (x y z, f_dc_*, f_rest_*, opacity, scale_*, rot_*) of a compressed file."""
    chunk, vertex = elements["chunk"], elements["vertex"]
    missing = [b for b in _BOUNDS if b not in chunk]
    if missing:
        raise MapReadError(path, f"compressed PLY: the chunk element lacks {missing}")
    n = len(vertex["packed_position"])
    n_chunks = len(chunk["min_x"])
    if n_chunks != math.ceil(n / CHUNK):
        raise MapReadError(path, f"compressed PLY: {n_chunks} chunk rows for {n} splats ({math.ceil(n / CHUNK)} "
                                 f"expected, one per {CHUNK})")
    ci = np.arange(n) // CHUNK

    def lerp(lo: str, hi: str, t: np.ndarray) -> np.ndarray:
        a, b = np.asarray(chunk[lo], np.float64)[ci], np.asarray(chunk[hi], np.float64)[ci]
        return a * (1 - t) + b * t

    packed = {p: np.asarray(vertex[p]).astype(np.uint32) for p in _PACKED}
    cols: dict[str, np.ndarray] = {}
    for i, (axis, shift, bits) in enumerate((("x", 21, 11), ("y", 11, 10), ("z", 0, 11))):
        cols[axis] = lerp(f"min_{axis}", f"max_{axis}", _unorm(packed["packed_position"], shift, bits))
        cols[f"scale_{i}"] = lerp(f"min_scale_{axis}", f"max_scale_{axis}",
                                  _unorm(packed["packed_scale"], shift, bits))

    rot = packed["packed_rotation"]
    others = np.stack([(_unorm(rot, shift, 10) - 0.5) * math.sqrt(2) for shift in (20, 10, 0)], -1)  # [n, 3]
    largest = np.sqrt(np.maximum(0.0, 1.0 - (others**2).sum(-1)))
    which = (rot >> 30).astype(np.int64)
    rest = np.array([[c for c in range(4) if c != w] for w in range(4)])  # [4, 3] the others' places
    quat = np.empty((n, 4))
    quat[np.arange(n)[:, None], rest[which]] = others
    quat[np.arange(n), which] = largest
    for i in range(4):
        cols[f"rot_{i}"] = quat[:, i]

    colour = packed["packed_color"]
    with_bounds = all(b in chunk for b in _COLOUR_BOUNDS)
    for i, (c, shift) in enumerate((("r", 24), ("g", 16), ("b", 8))):
        t = _unorm(colour, shift, 8)
        rgb = lerp(f"min_{c}", f"max_{c}", t) if with_bounds else t
        cols[f"f_dc_{i}"] = (rgb - 0.5) / SH_C0
    # A stored opacity of 0 or 255 would be an infinite logit: half a step inside instead.
    alpha = np.clip(_unorm(colour, 0, 8), 0.5 / 255, 1 - 0.5 / 255)
    cols["opacity"] = np.log(alpha / (1 - alpha))

    if "sh" in elements:
        sh = elements["sh"]
        if any(len(v) != n for v in sh.values()):
            raise MapReadError(path, f"compressed PLY: the sh element's row count differs from the {n} splats")
        for name, v in sh.items():
            q = np.asarray(v).astype(np.float64)
            t = np.where(q == 0, 0.0, np.where(q == 255, 1.0, (q + 0.5) / 256))
            cols[name] = (t - 0.5) * 8
    return cols
