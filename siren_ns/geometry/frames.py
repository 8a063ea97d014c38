"""Frames of nerfstudio runs: a run's model frame is its data frame moved by the dataparser transform."""

from __future__ import annotations

import torch

from siren_ns.geometry.sim3 import Sim3


def model_from_data(dataparser_transforms: dict) -> Sim3:
    """T_model_data from a run's dataparser_transforms.json: x_model = scale · (R x_data + t)."""
    M = torch.tensor(dataparser_transforms["transform"], dtype=torch.float64)
    s = float(dataparser_transforms["scale"])
    return Sim3(s, M[:3, :3], s * M[:3, 3])


def dataparser_transforms_of(T_model_data: Sim3) -> dict:
    """The inverse of `model_from_data`: a dataparser_transforms.json-style dict for T_model_data."""
    T = T_model_data
    return {"transform": torch.cat((T.R, (T.t / T.s)[:, None]), 1).tolist(), "scale": T.s}


def in_model_frames(T_target_source_data: Sim3, source_extra: dict, target_extra: dict) -> Sim3 | None:
    """The inverse of `in_data_frames`: a T_target_source between the runs' data frames, between their model
    frames; None when either map is not a run with a dataparser transform."""
    if "dataparser_transforms" not in source_extra or "dataparser_transforms" not in target_extra:
        return None
    T_ms = model_from_data(source_extra["dataparser_transforms"])
    T_mt = model_from_data(target_extra["dataparser_transforms"])
    return T_mt @ T_target_source_data @ T_ms.inverse()


def in_data_frames(T_target_source: Sim3, source_extra: dict, target_extra: dict) -> Sim3 | None:
    """T_target_source between the two robots' original data frames, or None when either map is not a run
    with a dataparser transform."""
    if "dataparser_transforms" not in source_extra or "dataparser_transforms" not in target_extra:
        return None
    T_ms = model_from_data(source_extra["dataparser_transforms"])
    T_mt = model_from_data(target_extra["dataparser_transforms"])
    return T_mt.inverse() @ T_target_source @ T_ms
