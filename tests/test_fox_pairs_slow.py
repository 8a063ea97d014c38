"""Slow: a real registration pair from the fox capture, built and registered on the CPU.

Frames 0-24 and 25-49 (no photo in both), the second part's poses moved by a seeded Sim(3) (scale 2.5, any
rotation, a translation of 40), each part trained as semantic-splatfacto (xfeat, images_8, seeded by
points triangulated from its own photos, no densification), then `ns-siren-register` on the two runs,
scored between the runs' data frames against the known transform; and the source map mirrored (a place no
proper Sim(3) aligns with the target: the fox scene is nearly mirror-symmetric, so this is the hard wrong input)
must not be trusted.

    ./scripts/test.sh -m slow -s tests/test_fox_pairs_slow.py
    SIREN_FOX_PAIR_STEPS=400 ./scripts/test.sh -m slow -s tests/test_fox_pairs_slow.py
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from siren_ns.bench.fox_pairs import FoxPairConfig, build_pair, register
from siren_ns.bench.pairs import mirrored
from siren_ns.io import read_map
from siren_ns.registration.fine import FineConfig
from siren_ns.registration.pipeline import CoarseConfig, RegistrationError, register_pair

FOX = Path(os.environ.get("SIREN_FOX_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "fox"))
STEPS = int(os.environ.get("SIREN_FOX_PAIR_STEPS", "250"))


@pytest.mark.slow
def test_fox_pair_registers_trusted_within_the_goals(tmp_path):
    if not (FOX / "transforms.json").is_file():
        pytest.skip(f"fox capture not found at {FOX} (set SIREN_FOX_DATA)")
    cfg = FoxPairConfig(capture=FOX, out=tmp_path / "pairs", steps=STEPS, feature_cache=tmp_path / "cache",
                        plain_ply=False)
    t0 = time.perf_counter()
    pair = build_pair(cfg)
    built = time.perf_counter() - t0
    r = register(pair, tmp_path / "registered")  # --force: the figures come back even when not trusted
    report = {k: r.get(k) for k in ("RE_deg", "TE_pct", "SE_pct", "trusted", "route", "reason", "inlier_fraction",
                                    "coverage_fraction", "wall_seconds", "returncode")}
    report.update(steps=STEPS, build_seconds=round(built, 1),
                  train_seconds=[pair.info["target"]["train_seconds"], pair.info["source"]["train_seconds"]],
                  seed_points=[pair.info["target"]["seed_points"], pair.info["source"]["seed_points"]])
    print(json.dumps(report, indent=2))
    assert r["returncode"] == 0, r["log"]
    assert r["RE_deg"] < 0.1 and r["TE_pct"] < 0.2 and r["SE_pct"] < 0.2, report
    assert r["trusted"], report
    try:
        wrong = register_pair(mirrored(read_map(pair.source_config)), read_map(pair.target_config), CoarseConfig(),
                              fine=FineConfig())
        assert not wrong.trusted, wrong.reason
    except RegistrationError:
        pass
