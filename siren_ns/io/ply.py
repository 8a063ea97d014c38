"""INRIA 3DGS .ply files, as ns-export writes them and SuperSplat / the INRIA viewer read them.

Vertex properties (float32): x y z, nx ny nz (zeros), f_dc_0..2, f_rest_0..3K-1 (channel-major:
f_rest_{c*K + k} is coefficient k of colour channel c), opacity (logit), scale_0..2 (log),
rot_0..3 (wxyz). Maps with degree-0 colour may instead carry uchar red green blue; 2D Gaussian Splatting's
surfel maps carry scale_0..1 only (read as flat discs, `SURFEL_LOG_THICKNESS`). PlayCanvas's compressed
.ply (SuperSplat, splat-transform: `compressed_ply`) is read too.

Per-Gaussian semantic features travel in extra columns `feat_0..feat_{D-1}` (float32), with
the encoder named in a header comment `siren_ns_encoder <name>`; viewers ignore both.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch

from siren_ns.gaussians import GaussianMap, sh_degree_of
from siren_ns.geometry.sh_rotation import rgb_to_sh
from siren_ns.io.atomic import atomic_path
from siren_ns.io.compressed_ply import decompress, is_compressed
from siren_ns.io.errors import MapReadError


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
ENCODER_COMMENT = "siren_ns_encoder"
SURFEL_LOG_THICKNESS = float(np.log(1e-2))
"""A 2D Gaussian Splatting map (two scales, the disc's normal the rotation's third axis) is read as flat 3D
Gaussians: the third axis gets this log-scale relative to the disc's smaller one (1 %)."""


def _parse_header(path: Path, raw: bytes):
    """-> (format, [(element name, count, [(property, numpy type or None for lists)])], comments, data offset)"""
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise MapReadError(path, "not a PLY file (no 'ply' magic or no end_header)")
    nl = raw.find(b"\n", end)
    if nl < 0:
        raise MapReadError(path, "PLY header is not terminated by a newline")
    header = raw[:nl].decode("ascii", errors="replace").splitlines()
    fmt, elements, comments = None, [], []
    for line in header[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "comment":
            comments.append(line[len("comment"):].strip())
        elif parts[0] == "element":
            try:
                elements.append((parts[1], int(parts[2]), []))
            except (IndexError, ValueError):
                raise MapReadError(path, f"malformed PLY element line {line!r}") from None
            if elements[-1][1] < 0:
                raise MapReadError(path, f"PLY element '{parts[1]}' has a negative count ({parts[2]})")
        elif parts[0] == "property":
            if not elements:
                raise MapReadError(path, "PLY property before any element")
            if parts[1] == "list":
                elements[-1][2].append((parts[-1], None))
            else:
                if parts[1] not in _PLY_TYPES:
                    raise MapReadError(path, f"unknown PLY property type {parts[1]!r}")
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise MapReadError(path, f"unsupported PLY format {fmt!r}")
    if not any(name == "vertex" for name, _, _ in elements):
        raise MapReadError(path, "PLY file has no 'vertex' element")
    return fmt, elements, comments, nl + 1


def _read_elements(path: Path) -> tuple[dict[str, dict], list[str]]:
    """Every element of a PLY file up to the last one a splat uses. -> ({element: {property: [count]}}, comments)"""
    if not path.exists():
        raise MapReadError(path, "file does not exist")
    raw = path.read_bytes()
    fmt, elements, comments, offset = _parse_header(path, raw)
    # Meshes and others may follow the splat data with elements of lists (faces); nothing after the last
    # element a splat file uses is read.
    used = max(i for i, (name, _, _) in enumerate(elements) if name in ("vertex", "chunk", "sh"))
    out: dict[str, dict] = {}
    if fmt == "ascii":
        lines = raw[offset:].decode(errors="replace").splitlines()
    for name, count, props in elements[:used + 1]:
        if any(t is None for _, t in props):
            raise MapReadError(path, f"list properties in the PLY element '{name}' are not Gaussian splat data")
        names = [p for p, _ in props]
        if len(set(names)) != len(names):
            twice = sorted({p for p in names if names.count(p) > 1})
            raise MapReadError(path, f"the PLY element '{name}' names properties more than once: {twice}")
        if fmt == "ascii":
            try:
                arr = np.loadtxt(lines[:count], dtype=np.float64, ndmin=2) if count else np.zeros((0, len(props)))
            except ValueError as e:
                raise MapReadError(path, f"malformed ASCII PLY data in element '{name}' ({e})") from None
            if arr.shape != (count, len(props)):
                raise MapReadError(path, f"ASCII PLY element '{name}' holds {arr.shape} values, expected {count} rows "
                                         f"of {len(props)}")
            lines = lines[count:]
            out[name] = {p: arr[:, i] for i, (p, _) in enumerate(props)}
            continue
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(p, order + t) for p, t in props])
        need = dtype.itemsize * count
        if len(raw) - offset < need:
            raise MapReadError(path, f"truncated: {len(raw) - offset} bytes left for the PLY element '{name}', {need} "
                                     f"expected for {count} rows")
        data = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
        offset += need
        out[name] = {p: data[p] for p in dtype.names}
    return out, comments


def _stack(cols: dict, names: list[str], path: Path) -> np.ndarray:
    missing = [n for n in names if n not in cols]
    if missing:
        raise MapReadError(path, f"missing PLY properties {missing}")
    return np.stack([np.asarray(cols[n], dtype=np.float32) for n in names], -1)


def _numbered(cols: dict, prefix: str) -> list[str]:
    pat = re.compile(re.escape(prefix) + r"(\d+)$")
    idx = sorted(int(m.group(1)) for n in cols if (m := pat.match(n)))
    return [f"{prefix}{i}" for i in idx]


def read_ply(path, drop_invalid: bool = False) -> GaussianMap:
    """Read a 3DGS .ply into a GaussianMap (float32, CPU).

    Non-finite Gaussians are an error naming their count, unless `drop_invalid` drops them.
    """
    path = Path(path)
    elements, comments = _read_elements(path)
    if is_compressed(elements):
        cols = decompress(elements, path)
    else:
        cols = elements["vertex"]
    return gaussian_map_from_columns(cols, comments, path, drop_invalid)


def gaussian_map_from_columns(cols: dict, comments: list[str], path: Path, drop_invalid: bool) -> GaussianMap:
    """A GaussianMap from the INRIA 3DGS columns (x y z, f_dc_*, f_rest_*, opacity, scale_*, rot_*, feat_*)."""
    n = len(next(iter(cols.values()))) if cols else 0
    if n == 0:
        raise MapReadError(path, "holds no Gaussians (its vertex element is empty)")
    means = _stack(cols, ["x", "y", "z"], path)
    if not any(k in cols for k in ("opacity", "scale_0", "rot_0")):
        raise MapReadError(path, "has points but no opacity, scale_* or rot_* properties: a point cloud, not a "
                                 "Gaussian splat map")
    if "f_dc_0" in cols:
        dc = _stack(cols, ["f_dc_0", "f_dc_1", "f_dc_2"], path)
    elif "red" in cols:
        rgb = _stack(cols, ["red", "green", "blue"], path)
        if np.issubdtype(np.asarray(cols["red"]).dtype, np.integer):
            rgb = rgb / 255.0
        dc = rgb_to_sh(rgb)
    else:
        raise MapReadError(path, "no colour properties (f_dc_* or red/green/blue)")
    rest_names = _numbered(cols, "f_rest_")
    if rest_names != [f"f_rest_{i}" for i in range(len(rest_names))] or len(rest_names) % 3:
        raise MapReadError(path, f"f_rest_* properties ({len(rest_names)}) are not 3 channels of consecutive coefficients")
    k = len(rest_names) // 3
    try:
        sh_degree_of(k)
    except ValueError:
        raise MapReadError(path, f"{len(rest_names)} f_rest_* properties match no SH degree (0, 9, 24 or 45 expected)") from None
    rest = _stack(cols, rest_names, path).reshape(n, 3, k).transpose(0, 2, 1) if k else np.zeros((n, 0, 3), np.float32)
    opacity = _stack(cols, ["opacity"], path)
    surfels = "scale_0" in cols and "scale_1" in cols and "scale_2" not in cols
    if surfels:
        scales = _stack(cols, ["scale_0", "scale_1"], path)
        scales = np.concatenate((scales, scales.min(1, keepdims=True) + SURFEL_LOG_THICKNESS), 1)
    else:
        scales = _stack(cols, ["scale_0", "scale_1", "scale_2"], path)
    rots = _stack(cols, ["rot_0", "rot_1", "rot_2", "rot_3"], path)
    feat_names = _numbered(cols, "feat_")
    feats = _stack(cols, feat_names, path) if feat_names else None
    encoder = next((c.split(None, 1)[1] for c in comments if c.startswith(ENCODER_COMMENT + " ")), None)

    gmap = GaussianMap(
        means=torch.from_numpy(means),
        quats=torch.from_numpy(rots),
        log_scales=torch.from_numpy(scales),
        opacity_logits=torch.from_numpy(opacity),
        sh_dc=torch.from_numpy(dc),
        sh_rest=torch.from_numpy(np.ascontiguousarray(rest)),
        features=None if feats is None else torch.from_numpy(feats),
        source=str(path),
        encoder=encoder if feats is not None else None,
        extra={**_rounding_note(cols, means), **({"surfels": True} if surfels else {})},
    )
    return drop_or_refuse_invalid(gmap, path, drop_invalid)


def _rounding_note(cols: dict, means: np.ndarray) -> dict:
    """{"position_rounding": largest change of a coordinate} when double-precision positions were rounded to
    float32 (a map far from the origin loses detail that way), else {}."""
    xyz = [np.asarray(cols[a]) for a in ("x", "y", "z")]
    if all(c.dtype != np.float64 for c in xyz):
        return {}
    with np.errstate(invalid="ignore"):
        err = np.nanmax(np.abs(np.stack(xyz, -1) - means.astype(np.float64)))
    return {"position_rounding": float(err)}


def drop_or_refuse_invalid(gmap: GaussianMap, path, drop_invalid: bool) -> GaussianMap:
    """Refuse (or, when asked, drop) Gaussians with NaN/inf parameters."""
    ok = gmap.finite_mask()
    bad = int((~ok).sum())
    if bad == 0:
        return gmap
    if not drop_invalid:
        raise MapReadError(path, f"{bad} of {len(gmap)} Gaussians have NaN/inf parameters (pass drop_invalid / --drop-invalid to drop them)")
    return gmap.select(ok)


def write_ply(gmap: GaussianMap, path) -> None:
    """Write a GaussianMap as a binary little-endian 3DGS .ply, atomically (float32, features as feat_*)."""
    m = gmap.detach().to("cpu")
    n, k = len(m), m.sh_rest.shape[1]
    cols = {"x": m.means[:, 0], "y": m.means[:, 1], "z": m.means[:, 2]}
    for name in ("nx", "ny", "nz"):
        cols[name] = torch.zeros(n)
    for c in range(3):
        cols[f"f_dc_{c}"] = m.sh_dc[:, c]
    rest = m.sh_rest.transpose(1, 2).reshape(n, 3 * k)
    for i in range(3 * k):
        cols[f"f_rest_{i}"] = rest[:, i]
    cols["opacity"] = m.opacity_logits[:, 0]
    for i in range(3):
        cols[f"scale_{i}"] = m.log_scales[:, i]
    for i in range(4):
        cols[f"rot_{i}"] = m.quats[:, i]
    if m.features is not None:
        for i in range(m.features.shape[1]):
            cols[f"feat_{i}"] = m.features[:, i]
    dtype = np.dtype([(name, "<f4") for name in cols])
    arr = np.empty(n, dtype=dtype)
    for name, t in cols.items():
        arr[name] = t.float().numpy()
    header = ["ply", "format binary_little_endian 1.0", "comment written by siren_ns"]
    if m.features is not None and m.encoder:
        header.append(f"comment {ENCODER_COMMENT} {m.encoder}")
    header.append(f"element vertex {n}")
    header += [f"property float {name}" for name in cols]
    header.append("end_header")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(arr.tobytes())
