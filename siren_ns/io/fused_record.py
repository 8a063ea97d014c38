"""The record of what a fused run was made from: `siren_fused.json` in the run folder.

ns-siren-register writes it beside the fused run's config.yml; ns-siren-finetune reads it (and copies it,
extended, into the runs it writes, so that a finetuned run can be finetuned again):

    {"format": "siren-fused/1",
     "frame": "...",                       # words: what T_fused_submap means
     "reference": 0,                        # index of the submap whose model frame the fused map is in
     "submaps": [{"path": "/abs/a.ply", "given_as": "a.ply", "gaussians": 4132,
                  "T_fused_submap": {Sim3.to_dict()}}, ...],
     "drop_invalid": false,                 # how the registration read the submaps
     "transform_json": "/abs/out/transform.json",
     "history": [...]}                      # finetuning steps, oldest first (absent for a fused run)

The record travels with the run folder, so it does not depend on where the registration's output folder is.
Runs written before the record existed are recognised through the registration's transform.json, which sits
in the output folder three levels above the run (OUT/<experiment>/<method>/<timestamp>/config.yml) and names
the run's config in doc["fused"]["config"].
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from siren_ns.geometry.frames import model_from_data
from siren_ns.geometry.sim3 import Sim3
from siren_ns.io.atomic import write_text_atomic
from siren_ns.io.errors import MapReadError

RECORD_NAME = "siren_fused.json"
FORMAT = "siren-fused/1"
FRAME_TEXT = ("the fused map is in the model frame of submap `reference`; T_fused_submap maps a submap's model "
              "coordinates into the fused map's")


@dataclass
class Submap:
    """One map the fused map was made from."""

    path: Path
    """Where the map was read from (absolute): a .ply or a nerfstudio run's config.yml."""
    T_fused_submap: Sim3
    """The submap's model coordinates -> the fused map's."""
    gaussians: Optional[int] = None
    """How many Gaussians the registration read from it (None: not recorded)."""
    given_as: str = ""
    """The path as given on the registration's command line."""


@dataclass
class FusedRecord:
    """What a fused run was made from."""

    submaps: list[Submap]
    """The maps, in registration order (the reference first)."""
    reference: int = 0
    """Index of the submap whose frame the fused map is in."""
    drop_invalid: bool = False
    """The registration dropped non-finite Gaussians while reading the submaps."""
    transform_json: Optional[Path] = None
    """The registration's transform.json."""
    history: list = field(default_factory=list)
    """Finetuning steps that led from the fused run to this one, oldest first (plain JSON dicts)."""
    path: Optional[Path] = None
    """The file this record was read from (None: built from transform.json, or not read)."""

    def T_fused_data(self) -> Optional[Sim3]:
        """The fused map's coordinates from the reference submap's data frame (the world of the capture it was
        trained on, by its run's dataparser_transforms.json); None when that submap is no nerfstudio run.
        Raises MapReadError when its dataparser_transforms.json is not readable."""
        ref = self.submaps[self.reference]
        config = ref.path / "config.yml" if ref.path.is_dir() else ref.path  # a run may be given by its folder
        dp = config.parent / "dataparser_transforms.json"
        if config.suffix not in (".yml", ".yaml") or not dp.is_file():
            return None
        try:
            T_model_data = model_from_data(json.loads(dp.read_text(encoding="utf-8")))
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, RuntimeError) as e:
            raise MapReadError(dp, f"not a readable dataparser transform ({type(e).__name__}: {e})") from None
        return ref.T_fused_submap @ T_model_data

    def to_json(self) -> dict:
        doc = {
            "format": FORMAT, "frame": FRAME_TEXT, "reference": self.reference,
            "submaps": [{"path": str(s.path), "given_as": s.given_as, "gaussians": s.gaussians,
                         "T_fused_submap": s.T_fused_submap.to_dict()} for s in self.submaps],
            "drop_invalid": self.drop_invalid,
            "transform_json": None if self.transform_json is None else str(self.transform_json),
        }
        if self.history:
            doc["history"] = self.history
        return doc


def write_fused_record(record: FusedRecord, run_dir) -> Path:
    """Write `record` as RUN_DIR/siren_fused.json, atomically. -> its path"""
    path = Path(run_dir) / RECORD_NAME
    write_text_atomic(path, json.dumps(record.to_json(), indent=2))
    return path


def _parse(doc, path: Path) -> FusedRecord:
    try:
        if doc.get("format") != FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {FORMAT!r}")
        submaps = [Submap(Path(s["path"]), Sim3.from_dict(s["T_fused_submap"]),
                          None if s.get("gaussians") is None else int(s["gaussians"]), str(s.get("given_as", "")))
                   for s in doc["submaps"]]
        if not submaps:
            raise ValueError("no submaps")
        reference = int(doc.get("reference", 0))
        if not 0 <= reference < len(submaps):
            raise ValueError(f"reference {reference} is not one of the {len(submaps)} submaps")
        tj = doc.get("transform_json")
        return FusedRecord(submaps, reference, bool(doc.get("drop_invalid", False)), None if tj is None else Path(tj),
                           list(doc.get("history", [])), path)
    except (AttributeError, KeyError, TypeError, ValueError, RuntimeError) as e:
        what = f"{type(e).__name__}: {e}" if isinstance(e, KeyError) else str(e)
        raise MapReadError(path, f"not a valid fused-run record ({what})") from None


def _from_transform_json(config: Path) -> Optional[FusedRecord]:
    """The record of a fused run written before siren_fused.json existed, from the registration's
    transform.json three levels above the run folder; None when there is none or it names another run."""
    tj = config.parent.parent.parent.parent / "transform.json"
    if not tj.is_file():
        return None
    try:
        doc = json.loads(tj.read_text(encoding="utf-8"))
        fused = Path(doc["fused"]["config"])
        if fused.resolve() != config.resolve():
            return None
        pairs = doc["pairs"]
        submaps = [Submap(Path(doc["reference"]).resolve(), Sim3.identity(), None, doc["reference"])]
        for p in pairs:
            if p["target"] != doc["reference"]:
                raise ValueError(f"pair {p['source']} -> {p['target']} is not registered to the reference")
            submaps.append(Submap(Path(p["source"]).resolve(), Sim3.from_dict(p["T_target_source"]), None, p["source"]))
    except (OSError, UnicodeDecodeError, AttributeError, KeyError, TypeError, ValueError) as e:
        raise MapReadError(tj, f"not a registration's transform.json ({type(e).__name__}: {e})") from None
    return FusedRecord(submaps, 0, False, tj.resolve(), [], None)


def read_fused_record(config) -> FusedRecord:
    """The record of the fused run whose config.yml is `config` (or the run folder holding it).
    Raises MapReadError (one line naming the file) when the run is no fused output of ns-siren-register."""
    config = Path(config)
    if config.is_dir():
        config = config / "config.yml"
    path = config.parent / RECORD_NAME
    if path.is_file():
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise MapReadError(path, f"not valid JSON ({e})") from None
        return _parse(doc if isinstance(doc, dict) else {}, path)
    record = _from_transform_json(config)
    if record is None:
        raise MapReadError(config, f"not a fused run of ns-siren-register: no {RECORD_NAME} beside it, and no "
                                   "transform.json of the registration that wrote it")
    return record
