"""nerfstudio splatfacto runs: a run's config.yml plus its newest nerfstudio_models/step-*.ckpt.

Nothing from the run is executed: config.yml is read with a YAML loader that turns nerfstudio's
`!!python/...` tags into plain data, and checkpoints are loaded with `weights_only=True`.
The run's dataset is not needed.
"""

from __future__ import annotations

import json
import pickle
import re
from collections.abc import Mapping
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np
import torch
import yaml

from siren_ns.gaussians import GaussianMap, sh_degree_of
from siren_ns.geometry.sh_rotation import rgb_to_sh
from siren_ns.geometry.frames import dataparser_transforms_of
from siren_ns.io.errors import MapReadError
from siren_ns.io.fused_record import RECORD_NAME, read_fused_record
from siren_ns.io.ply import drop_or_refuse_invalid

DEFAULT_MODEL_DIR = "nerfstudio_models"
GAUSS_PREFIX = "_model.gauss_params."
GAUSS_PARAMS = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")
SEMANTIC_KEY = GAUSS_PREFIX + "semantic_features"
"""Pipeline state key of the per-Gaussian semantic features [N, D] that semantic-splatfacto bakes."""
DATAPARSER_TRANSFORMS = "dataparser_transforms.json"

_STEP_RE = re.compile(r"step-(\d+)\.ckpt")
_PY_TAG = "tag:yaml.org,2002:python/"


# --- config.yml ---------------------------------------------------------------------------------


class PlainLoader(yaml.SafeLoader):
    """SafeLoader that reads any tag it does not know (nerfstudio's `!!python/object:...`,
    `!!python/object/apply:...`, `!!python/tuple`, ...) as the plain mapping, sequence or scalar
    underneath; nothing is imported or called. Paths become strings, `!!python/name:x` becomes "x"."""


def _construct_plain(loader: PlainLoader, node: yaml.Node):
    tag = node.tag
    for kind in ("name:", "module:"):
        if tag.startswith(_PY_TAG + kind):
            return tag[len(_PY_TAG + kind):]
    if isinstance(node, yaml.MappingNode):
        value = loader.construct_mapping(node, deep=True)
    elif isinstance(node, yaml.SequenceNode):
        value = loader.construct_sequence(node, deep=True)
    else:
        value = loader.construct_scalar(node)
    # pathlib.PosixPath (pathlib._local.* since 3.13) pickles as its parts
    cls = tag.rsplit(":", 1)[-1]
    if cls.startswith("pathlib.") and cls.endswith("Path") and isinstance(value, list):
        parts = [str(p) for p in value]
        if "Windows" in cls:
            return PureWindowsPath(*parts).as_posix()
        return str(PurePosixPath(*parts))
    return value


PlainLoader.add_constructor(None, _construct_plain)


MAP_SUFFIXES = (".ply", ".splat")
"""Map files, which read_run_config names as such rather than failing to parse them as YAML."""


def read_run_config(config_path) -> dict:
    """config.yml of a nerfstudio run as plain data (dicts, lists, str/int/float/bool/None)."""
    path = Path(config_path)
    if not path.is_file():
        raise MapReadError(path, "run config does not exist" if not path.exists() else "run config is not a file")
    with path.open("rb") as f:
        head = f.read(4)
    if head == b"ply\n" or head == b"ply\r" or path.suffix.lower() in MAP_SUFFIXES:
        raise MapReadError(path, "a Gaussian map file, not a nerfstudio run's config.yml (a run is named by its "
                                 "config.yml: <output-dir>/<experiment>/<method>/<timestamp>/config.yml)")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=PlainLoader)  # noqa: S506 - SafeLoader subclass
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        detail = " ".join(str(e).split())[:200]
        raise MapReadError(path, f"not a YAML file ({detail})") from None
    if not isinstance(data, dict) or not isinstance(data.get("method_name"), str):
        raise MapReadError(path, "not a nerfstudio run config (no method_name)")
    return data


def _model_config(cfg: dict) -> dict:
    pipeline = cfg.get("pipeline")
    model = pipeline.get("model") if isinstance(pipeline, dict) else None
    return model if isinstance(model, dict) else {}


# --- checkpoint ---------------------------------------------------------------------------------


def _float64_globals() -> list:
    scalar = np.float64(0.0).__reduce__()[0]  # numpy.core.multiarray.scalar, found without touching np.core
    return [
        # numpy 1.x and 2.x pickle np.float64 under different module names; same function
        (scalar, "numpy.core.multiarray.scalar"),
        (scalar, "numpy._core.multiarray.scalar"),
        np.dtype,
        type(np.dtype(np.float64)),  # numpy.dtypes.Float64DType: the unpickler BUILDs the dtype
    ]


def register_safe_globals() -> list:
    """Allow torch.load(weights_only=True) — the default since torch 2.6, used by nerfstudio's
    eval_setup — to read nerfstudio splatfacto checkpoints. Idempotent; returns what it allows.

    A checkpoint holds np.float64 learning rates (optimizers' param_groups "lr", schedulers'
    "_last_lr") because ExponentialDecayScheduler's lr lambda returns numpy floats. Unpickling one
    takes numpy's `scalar` reconstructor, `numpy.dtype` and the float64 dtype class, and only those.
    """
    wanted = _float64_globals()
    have = torch.serialization.get_safe_globals()
    missing = [g for g in wanted if g not in have]
    if missing:
        torch.serialization.add_safe_globals(missing)
    return wanted


_REFUSED_PATTERNS = ("was not an allowed global", "is blocked", "Can only build", "Can only create new object",
                     "Trying to call reduce for unrecognized function")


def _torch_error_detail(e: BaseException) -> str:
    """The informative line of torch.load's error, without its boilerplate."""
    skip = ("Weights only load failed", "Please file an issue", "Check the documentation", "(1)", "(2)",
            "WeightsUnpickler error:")
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    lines = [line for line in lines if not line.startswith(skip)] or [type(e).__name__]
    detail = lines[0].split(". This is an internal miniz error")[0]
    if not isinstance(e, (RuntimeError, pickle.UnpicklingError)):
        detail = f"{type(e).__name__}: {detail}" if detail != type(e).__name__ else detail
    return detail[:200]


def load_checkpoint(path: Path) -> dict:
    """A nerfstudio checkpoint, loaded with weights_only (after register_safe_globals); MapReadError naming
    the file when it is damaged, unreadable or holds more than tensors and plain data."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        detail = _torch_error_detail(e)
        if any(p in str(e) for p in _REFUSED_PATTERNS):
            raise MapReadError(path, f"checkpoint holds Python objects beyond tensors and plain data; "
                                     f"refusing to unpickle them ({detail})") from None
        raise MapReadError(path, f"checkpoint is truncated or corrupt ({detail})") from None
    except PermissionError as e:
        raise MapReadError(path, f"checkpoint cannot be read ({e.strerror})") from None
    except Exception as e:  # noqa: BLE001 - torch raises RuntimeError/EOFError/KeyError/... for damaged files
        raise MapReadError(path, f"checkpoint is truncated or corrupt ({_torch_error_detail(e)}); "
                                 "is training still writing it?") from None
    if not isinstance(ckpt, Mapping) or not isinstance(ckpt.get("pipeline"), Mapping):
        raise MapReadError(path, "not a nerfstudio checkpoint (no 'pipeline' state dict)")
    return ckpt


def run_checkpoints(config_path, cfg: dict) -> list[tuple[int, Path]]:
    """[(step, path)] of the run's step-*.ckpt files, by step (its model dir resolved beside config.yml)."""
    config_path = Path(config_path)
    rel = cfg.get("relative_model_dir") or DEFAULT_MODEL_DIR
    ckpt_dir = config_path.parent / str(rel)
    if not ckpt_dir.is_dir():
        raise MapReadError(config_path, f"no checkpoint directory {ckpt_dir}")
    steps = [(int(m.group(1)), p.name, p) for p in ckpt_dir.iterdir()
             if (m := _STEP_RE.fullmatch(p.name)) and p.is_file()]
    if not steps:
        raise MapReadError(config_path, f"no step-*.ckpt checkpoint in {ckpt_dir}")
    return [(step, path) for step, _, path in sorted(steps)]


def newest_checkpoint(config_path, cfg: dict) -> tuple[Path, int]:
    """(path, step) of the highest-numbered step-*.ckpt in the run's model dir."""
    step, path = run_checkpoints(config_path, cfg)[-1]
    return path, step


def _pipeline_tensors(ckpt_path: Path, pipeline: Mapping) -> dict:
    # DDP-wrapped models save "_model.module."; old splatfacto saved "_model.means" etc.
    state = {("_model." + k[len("_model.module."):] if k.startswith("_model.module.") else k): v
             for k, v in pipeline.items() if isinstance(k, str)}
    for prefix in (GAUSS_PREFIX, "_model."):
        found = {name: state.get(prefix + name) for name in GAUSS_PARAMS}
        if all(isinstance(t, torch.Tensor) for t in found.values()):
            break
    else:
        have = [n for n in GAUSS_PARAMS if isinstance(state.get(GAUSS_PREFIX + n), torch.Tensor)]
        what = f"missing {[GAUSS_PREFIX + n for n in GAUSS_PARAMS if n not in have]}" if have else \
            f"no {GAUSS_PREFIX}* tensors"
        raise MapReadError(ckpt_path, f"not a Gaussian splatting checkpoint ({what})")
    if isinstance(state.get(SEMANTIC_KEY), torch.Tensor):
        found["semantic"] = state[SEMANTIC_KEY]
    return found


def _check_shapes(ckpt_path: Path, t: dict, sh_degree) -> None:
    for name, tensor in t.items():
        if not tensor.is_floating_point():
            raise MapReadError(ckpt_path, f"{name} has dtype {tensor.dtype}, expected floating point")
    n = t["means"].shape[0] if t["means"].dim() == 2 else -1
    want = {"means": (n, 3), "scales": (n, 3), "quats": (n, 4), "features_dc": (n, 3), "opacities": (n, 1)}
    for name, shape in want.items():
        if tuple(t[name].shape) != shape:
            raise MapReadError(ckpt_path, f"{GAUSS_PREFIX}{name} has shape {tuple(t[name].shape)}, expected "
                                          f"({'N' if n < 0 else n}, {shape[1]})")
    rest = t["features_rest"]
    if rest.dim() != 3 or rest.shape[0] != n or rest.shape[2] != 3:
        raise MapReadError(ckpt_path, f"{GAUSS_PREFIX}features_rest has shape {tuple(rest.shape)}, "
                                      f"expected ({n}, K, 3)")
    try:
        degree = sh_degree_of(rest.shape[1])
    except ValueError:
        raise MapReadError(ckpt_path, f"{GAUSS_PREFIX}features_rest holds {rest.shape[1]} coefficients per channel, "
                                      "matching no SH degree (0, 3, 8 or 15 expected)") from None
    # splatfacto sizes features_rest from sh_degree, so a mismatch means config and checkpoint differ
    if isinstance(sh_degree, int) and sh_degree != degree:
        raise MapReadError(ckpt_path, f"features_rest holds degree-{degree} SH but the run config says "
                                      f"sh_degree {sh_degree}")
    sem = t.get("semantic")
    if sem is not None and (sem.dim() != 2 or sem.shape[0] != n):
        raise MapReadError(ckpt_path, f"semantic features have shape {tuple(sem.shape)}, expected ({n}, D)")


def _encoder_name(cfg: dict):
    """The model config's `encoder`, else the datamanager's (semantic-splatfacto keeps it there)."""
    pipeline = cfg.get("pipeline") if isinstance(cfg.get("pipeline"), dict) else {}
    datamanager = pipeline.get("datamanager") if isinstance(pipeline.get("datamanager"), dict) else {}
    for enc in (_model_config(cfg).get("encoder"), datamanager.get("encoder")):
        if isinstance(enc, dict):
            enc = enc.get("name")
        if enc and not isinstance(enc, (dict, list)):
            return str(enc)
    return None


def read_nerfstudio_run(config_path, drop_invalid: bool = False, step: int | None = None) -> GaussianMap:
    """Read a splatfacto (or semantic-splatfacto) run's newest checkpoint (or the one of `step`) into a
    GaussianMap (CPU).

    `config_path` is the run's config.yml (or the folder holding it). Non-finite Gaussians are an
    error naming their count, unless `drop_invalid` drops them.
    """
    config_path = Path(config_path)
    if config_path.is_dir():
        config_path = config_path / "config.yml"
    cfg = read_run_config(config_path)
    model_cfg = _model_config(cfg)
    if step is None:
        ckpt_path, file_step = newest_checkpoint(config_path, cfg)
    else:
        found = dict(run_checkpoints(config_path, cfg))
        if step not in found:
            raise MapReadError(config_path, f"no checkpoint of step {step} (steps: {sorted(found)})")
        ckpt_path, file_step = found[step], step
    register_safe_globals()
    ckpt = load_checkpoint(ckpt_path)
    t = _pipeline_tensors(ckpt_path, ckpt["pipeline"])
    _check_shapes(ckpt_path, t, model_cfg.get("sh_degree"))
    t = {k: v.detach().contiguous() if k == "semantic" else v.detach().to(torch.float32).contiguous()
         for k, v in t.items()}

    extra = {
        "config_path": str(config_path),
        "checkpoint": str(ckpt_path),
        "step": ckpt["step"] if isinstance(ckpt.get("step"), int) else file_step,
        "method_name": cfg["method_name"],
        "experiment_name": None if cfg.get("experiment_name") is None else str(cfg["experiment_name"]),
        "timestamp": None if cfg.get("timestamp") is None else str(cfg["timestamp"]),
    }
    transforms = config_path.parent / DATAPARSER_TRANSFORMS
    if transforms.is_file():
        try:
            extra["dataparser_transforms"] = json.loads(transforms.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            raise MapReadError(transforms, f"not valid JSON ({e})") from None
    if (config_path.parent / RECORD_NAME).is_file():
        # A fused (or finetuned) run's own dataparser transform, if any, is the identity of its rendered
        # dataset; what relates it to a capture is the reference submap's frame, which its record names.
        T_fused_data = read_fused_record(config_path).T_fused_data()
        extra.pop("dataparser_transforms", None)
        if T_fused_data is not None:
            extra["dataparser_transforms"] = dataparser_transforms_of(T_fused_data)

    if t["features_rest"].shape[1] == 0:
        # splatfacto at SH degree 0 keeps colour logits (rgb = sigmoid(features_dc)), not SH.
        t["features_dc"] = rgb_to_sh(torch.sigmoid(t["features_dc"]))
    semantic = t.get("semantic")
    gmap = GaussianMap(
        means=t["means"],
        quats=t["quats"],
        log_scales=t["scales"],
        opacity_logits=t["opacities"],
        sh_dc=t["features_dc"],
        sh_rest=t["features_rest"],
        features=semantic,
        source=str(config_path),
        encoder=_encoder_name(cfg) if semantic is not None else None,
        extra=extra,
    )
    return drop_or_refuse_invalid(gmap, ckpt_path, drop_invalid)
