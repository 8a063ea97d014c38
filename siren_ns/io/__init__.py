"""Reading and writing maps: 3DGS .ply files and nerfstudio runs."""

from __future__ import annotations

from pathlib import Path

from siren_ns.gaussians import GaussianMap
from siren_ns.io.errors import MapReadError
from siren_ns.io.nerfstudio_run import read_nerfstudio_run
from siren_ns.io.ply import read_ply, write_ply
from siren_ns.io.splat_file import read_splat

__all__ = ["read_map", "read_ply", "read_splat", "write_ply", "read_nerfstudio_run", "MapReadError"]

ACCEPTED = ("a 3DGS .ply file (INRIA or PlayCanvas compressed), a .splat file, a nerfstudio run's config.yml, "
            "or a run folder holding one")


def read_map(path, drop_invalid: bool = False) -> GaussianMap:
    """Read a map from a .ply, a .splat, a nerfstudio run's config.yml (.yml/.yaml), or a run folder."""
    path = Path(path)
    if path.is_dir():
        if (path / "config.yml").is_file():
            return read_nerfstudio_run(path / "config.yml", drop_invalid=drop_invalid)
        raise MapReadError(path, f"folder holds no config.yml; expected {ACCEPTED}")
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return read_ply(path, drop_invalid=drop_invalid)
    if suffix == ".splat":
        return read_splat(path, drop_invalid=drop_invalid)
    if suffix in (".yml", ".yaml"):
        return read_nerfstudio_run(path, drop_invalid=drop_invalid)
    if not path.exists():
        raise MapReadError(path, f"file does not exist; expected {ACCEPTED}")
    raise MapReadError(path, f"unsupported kind of map file; expected {ACCEPTED}")
