"""Smoke test of scripts/bench_coarse.py: one small easy scene, SIREN-R and the classical Open3D pipeline."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

pytest.importorskip("open3d")

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_coarse.py"


def _load():
    spec = importlib.util.spec_from_file_location("bench_coarse", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_coarse_smoke(tmp_path):
    bench = _load()
    out_json, out_md = tmp_path / "coarse.json", tmp_path / "coarse.md"
    result = bench.main(["--suites", "easy", "--seeds", "1", "--n-gaussians", "8000", "--refusal-seeds", "0",
                         "--methods", "SIREN-R", "open3d-classical-pipeline",
                         "--json", str(out_json), "--markdown", str(out_md)])
    data = json.loads(out_json.read_text())
    assert data["complete"] and result["complete"]
    runs = {r["method"]: r for r in data["runs"]}
    assert set(runs) == {"SIREN-R", "open3d-classical-pipeline"}
    for name, r in runs.items():
        assert r["error"] is None, (name, r["error"])
        for key in ("re_deg", "te_pct", "se_pct", "seconds"):
            assert r[key] is not None and math.isfinite(r[key]), (name, key, r[key])
    ours = runs["SIREN-R"]
    assert ours["success"] and ours["re_deg"] < 1.0 and ours["te_pct"] < 1.0
    assert isinstance(ours["trusted"], bool)
    agg = data["aggregates"]["easy"]["SIREN-R"]
    assert agg["runs"] == 1 and agg["successes"] == 1
    md = out_md.read_text()
    assert "| SIREN-R |" in md and "| open3d-classical-pipeline |" in md and "CPU cores" in md


def test_bench_coarse_streams_register_each_pair_with_several_seeds(tmp_path, monkeypatch):
    bench = _load()
    used = []
    real = bench.run_ours
    monkeypatch.setattr(bench, "run_ours", lambda name, pair, seed: used.append(seed) or real(name, pair, seed))
    result = bench.main(["--suites", "easy", "--seeds", "1", "--n-gaussians", "8000", "--refusal-seeds", "0",
                         "--methods", "SIREN-R", "--streams", "2", "--json", str(tmp_path / "c.json")])
    runs = result["runs"]
    assert [(r["seed"], r["stream"]) for r in runs] == [(0, 0), (0, 1)] and used == [0, bench.STREAM_STRIDE]
    assert result["aggregates"]["easy"]["SIREN-R"]["runs"] == 2 and result["settings"]["streams"] == 2
    assert "2 streams per pair" in result["markdown"]
