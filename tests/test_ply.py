"""INRIA 3DGS .ply: exact round trip, files as ns-export writes them, and bad input."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import pytest
import torch

from siren_ns.io.errors import MapReadError
from siren_ns.io.ply import read_ply, write_ply

from conftest import random_map


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("n_features", [0, 7])
def test_round_trip_is_exact(tmp_path, degree, n_features):
    gmap = random_map(50, sh_degree=degree, n_features=n_features)
    path = tmp_path / "map.ply"
    write_ply(gmap, path)
    back = read_ply(path)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest"):
        assert torch.equal(getattr(back, name), getattr(gmap, name)), name
    if n_features:
        assert torch.equal(back.features, gmap.features) and back.encoder == "test"
    else:
        assert back.features is None
    assert not list(tmp_path.glob(".*tmp"))  # no temporary left behind


def _nerfstudio_export(path, gmap, rgb=False):
    """Write a .ply exactly as nerfstudio 1.1.5's `ns-export gaussian-splat` does."""
    from nerfstudio.scripts.exporter import ExportGaussianSplat

    n = len(gmap)
    t = OrderedDict()
    means = gmap.means.numpy()
    t["x"], t["y"], t["z"] = means[:, 0], means[:, 1], means[:, 2]
    for k in ("nx", "ny", "nz"):
        t[k] = np.zeros(n, dtype=np.float32)
    if rgb:
        colors = (np.clip(gmap.sh_dc.numpy() * 0.28209479177387814 + 0.5, 0, 1) * 255).astype(np.uint8)
        t["red"], t["green"], t["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    else:
        for i in range(3):
            t[f"f_dc_{i}"] = gmap.sh_dc.numpy()[:, i, None]
        rest = gmap.sh_rest.transpose(1, 2).reshape(n, -1).numpy()
        for i in range(rest.shape[1]):
            t[f"f_rest_{i}"] = rest[:, i, None]
    t["opacity"] = gmap.opacity_logits.numpy()
    for i in range(3):
        t[f"scale_{i}"] = gmap.log_scales.numpy()[:, i, None]
    for i in range(4):
        t[f"rot_{i}"] = gmap.quats.numpy()[:, i, None]
    ExportGaussianSplat.write_ply(str(path), n, t)


def test_reads_nerfstudio_export(tmp_path):
    gmap = random_map(30, sh_degree=3)
    _nerfstudio_export(tmp_path / "splat.ply", gmap)
    back = read_ply(tmp_path / "splat.ply")
    assert torch.equal(back.sh_rest, gmap.sh_rest) and torch.equal(back.means, gmap.means)
    _nerfstudio_export(tmp_path / "rgb.ply", gmap, rgb=True)
    rgb = read_ply(tmp_path / "rgb.ply")
    assert rgb.sh_degree == 0
    want = torch.clamp(gmap.sh_dc * 0.28209479177387814 + 0.5, 0, 1)
    assert (rgb.sh_dc * 0.28209479177387814 + 0.5 - want).abs().max() <= 1 / 255 + 1e-6


def test_reads_big_endian_and_ascii(tmp_path):
    header = "ply\nformat {fmt} 1.0\nelement vertex 2\n" + "".join(
        f"property float {p}\n" for p in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    ) + "end_header\n"
    rows = np.arange(28, dtype=np.float32).reshape(2, 14)
    (tmp_path / "be.ply").write_bytes(header.format(fmt="binary_big_endian").encode() + rows.astype(">f4").tobytes())
    (tmp_path / "a.ply").write_text(header.format(fmt="ascii") + "\n".join(" ".join(map(str, r)) for r in rows) + "\n")
    for name in ("be.ply", "a.ply"):
        m = read_ply(tmp_path / name)
        assert m.means.tolist() == [[0, 1, 2], [14, 15, 16]] and m.quats[1].tolist() == [24, 25, 26, 27]


def test_reads_2d_gaussian_splatting_surfels_as_flat_discs(tmp_path):
    """2DGS writes 3DGS's columns with two scales: the disc spans the rotation's first two axes."""
    g = torch.Generator().manual_seed(0)
    n = 40
    cols = {"x": torch.randn(n, generator=g), "y": torch.randn(n, generator=g), "z": torch.randn(n, generator=g)}
    cols.update({f"f_dc_{i}": torch.rand(n, generator=g) for i in range(3)})
    cols["opacity"] = torch.randn(n, generator=g)
    su, sv = torch.rand(n, generator=g) - 3, torch.rand(n, generator=g) - 4
    cols["scale_0"], cols["scale_1"] = su, sv
    q = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    cols.update({f"rot_{i}": q[:, i] for i in range(4)})
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n" + "".join(
        f"property float {k}\n" for k in cols) + "end_header\n"
    rows = torch.stack(list(cols.values()), 1).numpy().astype("<f4")
    (tmp_path / "surfels.ply").write_bytes(header.encode() + rows.tobytes())
    m = read_ply(tmp_path / "surfels.ply")
    assert m.extra.get("surfels") and torch.equal(m.log_scales[:, :2], torch.stack((su, sv), 1))
    thin = torch.minimum(su, sv).exp() * 0.01
    assert torch.allclose(m.log_scales[:, 2].exp(), thin, rtol=1e-5)
    from siren_ns.geometry.quaternions import quat_to_rotmat

    R = quat_to_rotmat(m.quats.double())
    cov = R @ torch.diag_embed(m.log_scales.double().exp() ** 2) @ R.transpose(1, 2)
    normal = torch.linalg.eigh(cov).eigenvectors[:, :, 0]  # the shortest axis
    assert ((normal * R[:, :, 2]).sum(-1).abs() > 1 - 1e-9).all()


def _write_good(tmp_path, **kw):
    p = tmp_path / "good.ply"
    write_ply(random_map(20, **kw), p)
    return p


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(MapReadError, match="does not exist") as e:
        read_ply(tmp_path / "missing.ply")
    assert "missing.ply" in str(e.value)
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"\x89PNG not a ply")
    with pytest.raises(MapReadError, match="not a PLY file"):
        read_ply(junk)
    good = _write_good(tmp_path)
    trunc = tmp_path / "trunc.ply"
    trunc.write_bytes(good.read_bytes()[:-10])
    with pytest.raises(MapReadError, match="truncated") as e:
        read_ply(trunc)
    assert str(trunc) in str(e.value)
    twice = tmp_path / "twice.ply"
    twice.write_bytes(good.read_bytes().replace(b"property float y\n", b"property float x\n", 1))
    with pytest.raises(MapReadError, match=r"more than once: \['x'\]"):
        read_ply(twice)
    empty = tmp_path / "empty.ply"
    raw = good.read_bytes()
    empty.write_bytes(raw[:raw.index(b"end_header\n") + 11].replace(b"element vertex 20\n", b"element vertex 0\n", 1))
    with pytest.raises(MapReadError, match="holds no Gaussians"):
        read_ply(empty)
    negative = tmp_path / "negative.ply"
    negative.write_bytes(good.read_bytes().replace(b"element vertex 20\n", b"element vertex -5\n", 1))
    with pytest.raises(MapReadError, match="negative count"):
        read_ply(negative)


def test_sh_count_matching_no_degree(tmp_path):
    good = _write_good(tmp_path, sh_degree=1)  # 9 f_rest columns
    raw = good.read_bytes()
    bad = raw.replace(b"property float f_rest_8\n", b"property float f_rest_8\nproperty float f_rest_9\n", 1)
    n_extra = 20 * 4  # one more float per vertex
    p = tmp_path / "badsh.ply"
    p.write_bytes(bad + b"\0" * n_extra)
    with pytest.raises(MapReadError, match="f_rest"):
        read_ply(p)


def test_nan_gaussians_are_counted_and_dropped_only_when_asked(tmp_path):
    gmap = random_map(20)
    gmap.means[3, 0] = float("nan")
    gmap.log_scales[7, 1] = float("inf")
    p = tmp_path / "nan.ply"
    write_ply(gmap, p)
    before = p.read_bytes()
    with pytest.raises(MapReadError, match="2 of 20 Gaussians have NaN/inf"):
        read_ply(p)
    assert len(read_ply(p, drop_invalid=True)) == 18
    assert p.read_bytes() == before  # input untouched


def test_failed_write_leaves_existing_file_intact(tmp_path, monkeypatch):
    p = _write_good(tmp_path)
    before = p.read_bytes()
    bad = random_map(5)

    class FailingFile:
        def __init__(self, path, mode):
            self.f = open(path, mode)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            raise RuntimeError("disk full")

    monkeypatch.setattr("siren_ns.io.ply.open", FailingFile, raising=False)
    with pytest.raises(RuntimeError):
        write_ply(bad, p)
    assert p.read_bytes() == before
    assert not list(tmp_path.glob(".*tmp"))


def test_finite_mask_of_empty_and_partly_invalid_maps():
    gmap = random_map(6, n_features=3)
    gmap.features[2, 1] = float("nan")
    gmap.opacity_logits[4, 0] = float("-inf")
    assert gmap.finite_mask().tolist() == [True, True, False, True, False, True]
    assert gmap.select(torch.zeros(6, dtype=torch.bool)).finite_mask().shape == (0,)


def test_json_outputs_are_strict(tmp_path):
    import json

    from siren_ns.io.atomic import write_json_atomic

    write_json_atomic(tmp_path / "doc.json", {"a": float("nan"), "b": [1.5, float("inf")], "c": {"d": 2}})
    text = (tmp_path / "doc.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.5, None], "c": {"d": 2}}
