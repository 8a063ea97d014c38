"""Splat files other tools write: PlayCanvas's compressed .ply (SuperSplat, splat-transform) and antimatter15's
.splat. Each is written here by an encoder that follows the format's description, independently of the
readers; decoded maps must match within each field's quantisation step."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from siren_ns.io import read_map
from siren_ns.io.errors import MapReadError
from siren_ns.io.ply import read_ply

from conftest import random_map

C0 = 0.28209479177387814


def _quantise(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, bits: int) -> np.ndarray:
    span = np.where(hi > lo, hi - lo, 1.0)
    return np.clip(np.round((x - lo) / span * ((1 << bits) - 1)), 0, (1 << bits) - 1).astype(np.uint32)


def _pack_111011(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    q = [_quantise(v[:, i], lo[:, i], hi[:, i], b) for i, b in enumerate((11, 10, 11))]
    return (q[0] << 21) | (q[1] << 11) | q[2]


def _pack_rotation(quats: np.ndarray) -> np.ndarray:
    q = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    which = np.abs(q).argmax(1)
    q = q * np.sign(q[np.arange(len(q)), which])[:, None]  # the largest component positive
    packed = which.astype(np.uint32) << 30
    for row in range(len(q)):
        others = [q[row, c] for c in range(4) if c != which[row]]
        for shift, v in zip((20, 10, 0), others):
            packed[row] |= np.uint32(np.clip(np.round((v / math.sqrt(2) + 0.5) * 1023), 0, 1023)) << shift
    return packed


def write_compressed_ply(path, gmap, colour_bounds: bool = True) -> None:
    """A compressed .ply as the format describes it: 256 splats per chunk, bounds per chunk."""
    n = len(gmap)
    means, scales = gmap.means.double().numpy(), gmap.log_scales.double().numpy()
    rgb = np.clip(gmap.sh_dc.double().numpy() * C0 + 0.5, 0, 1)
    chunks = [slice(i, min(i + 256, n)) for i in range(0, n, 256)]
    ci = np.arange(n) // 256
    bounds = {}
    for name, v in (("", means), ("scale_", scales), ("c", rgb)):
        bounds[name] = (np.stack([v[c].min(0) for c in chunks]), np.stack([v[c].max(0) for c in chunks]))
    pos = _pack_111011(means, bounds[""][0][ci], bounds[""][1][ci])
    sca = _pack_111011(scales, bounds["scale_"][0][ci], bounds["scale_"][1][ci])
    lo, hi = bounds["c"] if colour_bounds else (np.zeros((len(chunks), 3)), np.ones((len(chunks), 3)))
    col = [_quantise(rgb[:, i], lo[ci, i], hi[ci, i], 8) for i in range(3)]
    alpha = _quantise(torch.sigmoid(gmap.opacity_logits[:, 0]).double().numpy(), np.zeros(n), np.ones(n), 8)
    packed_colour = (col[0] << 24) | (col[1] << 16) | (col[2] << 8) | alpha
    rot = _pack_rotation(gmap.quats.double().numpy())
    k = gmap.sh_rest.shape[1]
    rest = gmap.sh_rest.transpose(1, 2).reshape(n, 3 * k).double().numpy()
    sh = np.clip(np.trunc((rest / 8 + 0.5) * 256), 0, 255).astype(np.uint8)

    chunk_props = [f"{m}_{a}" for m in ("min", "max") for a in "xyz"] + [
        f"{m}_scale_{a}" for m in ("min", "max") for a in "xyz"]
    chunk_cols = [bounds[""][0], bounds[""][1], bounds["scale_"][0], bounds["scale_"][1]]
    if colour_bounds:
        chunk_props += [f"{m}_{c}" for m in ("min", "max") for c in "rgb"]
        chunk_cols += [bounds["c"][0], bounds["c"][1]]
    chunk_data = np.concatenate(chunk_cols, 1).astype("<f4")
    header = ["ply", "format binary_little_endian 1.0", f"element chunk {len(chunks)}"]
    header += [f"property float {p}" for p in chunk_props]
    header += [f"element vertex {n}"] + [f"property uint {p}" for p in
                                          ("packed_position", "packed_rotation", "packed_scale", "packed_color")]
    if k:
        header += [f"element sh {n}"] + [f"property uchar f_rest_{i}" for i in range(3 * k)]
    header.append("end_header")
    vertex = np.stack((pos, rot, sca, packed_colour), 1).astype("<u4")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        f.write(chunk_data.tobytes() + vertex.tobytes() + (sh.tobytes() if k else b""))


def _rotation_angles_deg(qa: torch.Tensor, qb: torch.Tensor) -> torch.Tensor:
    qa = torch.nn.functional.normalize(qa.double(), dim=-1)
    qb = torch.nn.functional.normalize(qb.double(), dim=-1)
    return torch.rad2deg(2 * torch.acos((qa * qb).sum(-1).abs().clamp(max=1)))


@pytest.mark.parametrize("degree", [0, 1, 3])
@pytest.mark.parametrize("colour_bounds", [True, False])
def test_compressed_ply_decodes_within_its_quantisation(tmp_path, degree, colour_bounds):
    gmap = random_map(600, sh_degree=degree, seed=3)  # three chunks, the last one partial
    path = tmp_path / "scene.compressed.ply"
    write_compressed_ply(path, gmap, colour_bounds)
    back = read_map(path)
    assert len(back) == 600 and back.sh_degree == degree and back.features is None
    # Each chunk spans about the whole random map: one step is its extent over 2047 (x, z) or 1023 (y).
    span = gmap.means.max(0).values - gmap.means.min(0).values
    step = span / torch.tensor([2047.0, 1023.0, 2047.0])
    assert ((back.means - gmap.means).abs() <= step * 0.51 + 1e-6).all()
    s_span = gmap.log_scales.max(0).values - gmap.log_scales.min(0).values
    assert ((back.log_scales - gmap.log_scales).abs() <= s_span / 1023 * 0.51 + 1e-6).all()
    # 10 bits over ±1/√2 per component: a fraction of a degree.
    assert _rotation_angles_deg(back.quats, gmap.quats).max() < 0.5
    rgb = (gmap.sh_dc * C0 + 0.5).clamp(0, 1)
    assert ((back.sh_dc * C0 + 0.5) - rgb).abs().max() <= 0.51 / 255 + 1e-6
    assert (torch.sigmoid(back.opacity_logits) - torch.sigmoid(gmap.opacity_logits)).abs().max() <= 0.51 / 255 + 1e-6
    if degree:
        inside = gmap.sh_rest.abs() < 3.9
        assert ((back.sh_rest - gmap.sh_rest).abs()[inside] <= 8 / 256 + 1e-6).all()


def test_compressed_ply_bit_layout(tmp_path):
    """One splat packed by hand: each field's bits land in the field the format gives them."""
    header = "\n".join(["ply", "format binary_little_endian 1.0", "element chunk 1"]
                       + [f"property float {m}_{a}" for m in ("min", "max") for a in "xyz"]
                       + [f"property float {m}_scale_{a}" for m in ("min", "max") for a in "xyz"]
                       + ["element vertex 1"] + [f"property uint {p}" for p in
                                                 ("packed_position", "packed_rotation", "packed_scale", "packed_color")]
                       + ["end_header"]) + "\n"
    chunk = np.array([0, 10, 20, 2047, 1033, 2067, -5, -5, -5, -5 + 2047, -5 + 1023, -5 + 2047], "<f4")
    position = (1 << 21) | (2 << 11) | 3  # one unit per step: x = 0 + 1, y = 10 + 2, z = 20 + 3
    scale = (100 << 21) | (200 << 11) | 300
    # rot_2 largest; the others (rot_0, rot_1, rot_3) at 0 (the middle of 10 bits is 511.5: 1023 / 2 rounds)
    v = lambda x: int(round((x / math.sqrt(2) + 0.5) * 1023))  # noqa: E731
    rotation = (2 << 30) | (v(0.6) << 20) | (v(0.0) << 10) | v(0.0)
    colour = (255 << 24) | (0 << 16) | (51 << 8) | 204
    vertex = np.array([position, rotation, scale, colour], "<u4")
    path = tmp_path / "one.ply"
    path.write_bytes(header.encode() + chunk.tobytes() + vertex.tobytes())
    m = read_ply(path)
    assert m.means[0].tolist() == pytest.approx([1, 12, 23], abs=1e-4)
    assert m.log_scales[0].tolist() == pytest.approx([95, 195, 295], abs=1e-4)
    q = torch.nn.functional.normalize(m.quats[0].double(), dim=0)
    assert q.tolist() == pytest.approx([0.6, 0.0, 0.8, 0.0], abs=2e-3)
    assert (m.sh_dc[0] * C0 + 0.5).tolist() == pytest.approx([1.0, 0.0, 0.2], abs=1e-5)
    assert float(torch.sigmoid(m.opacity_logits[0, 0])) == pytest.approx(0.8, abs=1e-5)


def test_compressed_ply_with_wrong_chunk_count_is_refused(tmp_path):
    path = tmp_path / "bad.ply"
    write_compressed_ply(path, random_map(300, sh_degree=0))
    raw = path.read_bytes().replace(b"element chunk 2", b"element chunk 1", 1)
    path.write_bytes(raw)
    with pytest.raises(MapReadError, match="chunk rows for 300 splats") as e:
        read_ply(path)
    assert "bad.ply" in str(e.value)


def write_splat(path, gmap) -> None:
    """antimatter15's .splat: position, linear scale, RGBA bytes, rotation bytes (q * 128 + 128)."""
    n = len(gmap)
    rec = np.zeros(n, np.dtype([("p", "<f4", 3), ("s", "<f4", 3), ("c", "u1", 4), ("r", "u1", 4)]))
    rec["p"] = gmap.means.numpy()
    rec["s"] = gmap.log_scales.exp().numpy()
    rgb = np.clip(gmap.sh_dc.numpy() * C0 + 0.5, 0, 1)
    rec["c"][:, :3] = np.round(rgb * 255)
    rec["c"][:, 3] = np.round(torch.sigmoid(gmap.opacity_logits[:, 0]).numpy() * 255)
    q = torch.nn.functional.normalize(gmap.quats, dim=-1).numpy()
    rec["r"] = np.clip(np.round(q * 128 + 128), 0, 255)
    path.write_bytes(rec.tobytes())


def test_splat_file_decodes_within_its_quantisation(tmp_path):
    gmap = random_map(200, sh_degree=0, seed=5)
    path = tmp_path / "scene.splat"
    write_splat(path, gmap)
    back = read_map(path)
    assert len(back) == 200 and back.sh_degree == 0
    assert torch.allclose(back.means, gmap.means) and torch.allclose(back.log_scales, gmap.log_scales, atol=1e-5)
    assert _rotation_angles_deg(back.quats, gmap.quats).max() < 1.5  # 8 bits per component
    assert ((back.sh_dc * C0 + 0.5) - (gmap.sh_dc * C0 + 0.5).clamp(0, 1)).abs().max() <= 0.51 / 255 + 1e-6


def test_bad_splat_file_names_the_file(tmp_path):
    path = tmp_path / "cut.splat"
    path.write_bytes(b"\0" * 33)
    with pytest.raises(MapReadError, match="multiple of the 32-byte") as e:
        read_map(path)
    assert "cut.splat" in str(e.value)


def test_point_cloud_ply_is_named_as_such(tmp_path):
    path = tmp_path / "points3D.ply"
    header = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n" \
             "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 0\n" \
             "property list uchar int vertex_indices\nend_header\n"
    path.write_text(header + "0 0 0 255 0 0\n1 1 1 0 255 0\n")
    with pytest.raises(MapReadError, match="a point cloud, not a Gaussian splat map") as e:
        read_map(path)
    assert "points3D.ply" in str(e.value)


def test_double_precision_positions_report_their_float32_rounding(tmp_path):
    gmap = random_map(50, sh_degree=0, seed=2)
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]
    rows = np.concatenate([gmap.means.double().numpy() + np.array([1.0e6, 0.0, 0.0]), gmap.sh_dc.numpy(),
                           gmap.opacity_logits.numpy(), gmap.log_scales.numpy(), gmap.quats.numpy()], 1)
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 50\n" + "".join(
        f"property double {n}\n" for n in names) + "end_header\n"
    far, near = tmp_path / "far.ply", tmp_path / "near.ply"
    far.write_bytes(header.encode() + rows.astype("<f8").tobytes())
    rows[:, 0] -= 1.0e6
    near.write_bytes(header.encode() + rows.astype("<f8").tobytes())
    rounding = read_ply(far).extra["position_rounding"]
    assert 1e-3 < rounding <= 1 / 32 + 1e-9  # float32 spacing near 1e6 is 1/16
    assert read_ply(near).extra["position_rounding"] < 1e-6
