#!/usr/bin/env python
"""Coarse registration benchmark: SIREN-NR / SIREN-R (with and without the polish) against Open3D, in one run.

For each suite (`siren_ns.bench.pairs.SUITES`: easy, hard) and seed, one synthetic map pair is made with a
known T_target_source; every method registers the source map into the target map from scratch. A suite named
`<suite>-plain` is the same pair with its feature columns dropped, as a plain 3DGS .ply from another trainer
would be: our semantic and auto routes then lift xfeat features from rendered views first (the lifting time
is reported apart), the geometric route and Open3D use the geometry alone.

    .venv/bin/python scripts/bench_coarse.py --seeds 20 --json bench_out/coarse.json --markdown bench_out/coarse.md
    .venv/bin/python scripts/bench_coarse.py --seeds 2 --methods SIREN-R open3d-classical-pipeline
    .venv/bin/python scripts/bench_coarse.py --suites hard-plain --seeds 10 --streams 3 --methods "auto (default)"

Metrics (docs: shared/DESIGN.md, "Evaluation protocol"):
  RE  geodesic rotation error, degrees;
  TE  RMS over the source map's overlap Gaussians of ‖T̂x − Tx‖, in % of the target's robust extent;
  SE  |ŝ/s − 1| in %;
  success: RE < 1° and TE < 1 %.
A run that raised (ours: RegistrationError, i.e. a refusal; Open3D: a recorded error) counts as a failure
with RE = TE = SE = ∞ in the medians.

Open3D's methods get all Gaussian centres of each map (floaters included, no opacity filter: the input ours
sees before its own filters) with colours from the SH DC term, each cloud subsampled (seeded) to at most
`--max-points`, the cap ours applies after its filters.

A "refusals" section runs SIREN-R+polish on disjoint crops (overlap 0) of the first seeds: any result
that is trusted there is a false accept.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.geometry import metrics
from siren_ns.geometry.sh_rotation import sh_to_rgb
from siren_ns.io.atomic import write_text_atomic
from siren_ns.registration.fine import FineConfig
from siren_ns.registration.pipeline import CoarseConfig, register_pair
from siren_ns.registration.polish import PolishConfig

_NO_POLISH = PolishConfig(enabled=False)
OURS: dict[str, CoarseConfig] = {
    "SIREN-NR": CoarseConfig(route="semantic", method="nr", polish=_NO_POLISH),
    "SIREN-NR+polish": CoarseConfig(route="semantic", method="nr"),
    "SIREN-R": CoarseConfig(route="semantic", method="r", polish=_NO_POLISH),
    "SIREN-R+polish": CoarseConfig(route="semantic", method="r"),
    "SIREN-R+polish+cov": CoarseConfig(route="semantic", method="r", covariance_weight=1.0),
    "geometric": CoarseConfig(route="geometric"),
    "auto (default)": CoarseConfig(),
    "auto + fine (ns-siren-register)": CoarseConfig(),
}
WITH_FINE = {"auto + fine (ns-siren-register)"}
"""Methods run with the fine stage after the coarse one (its defaults): what `ns-siren-register` does."""
REFUSAL_METHOD = "auto (default)"
"""The refusal check's method unless --refusal-method names another (`auto + fine ...` exercises the trust
that the fine stage's confirmation may give a local support)."""
PLAIN = "-plain"
# The Open3D method names, kept here as plain strings so that `--help` works without importing open3d.
OPEN3D_BASE = ("open3d-ransac-fpfh", "open3d-fgr", "open3d-icp-point-to-plane", "open3d-colored-icp",
               "open3d-classical-pipeline")
TRUE_SCALE = "+true-scale"
OPEN3D = tuple(OPEN3D_BASE) + tuple(m + TRUE_SCALE for m in OPEN3D_BASE)
ALL_METHODS = tuple(OURS) + OPEN3D

RE_MAX_DEG, TE_MAX_PCT = 1.0, 1.0


# ---------------------------------------------------------------------------------------------
# Environment


def machine() -> dict:
    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu_count": os.cpu_count(), "cpu_model": model or platform.machine(),
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "torch": torch.__version__, "platform": platform.platform()}
    try:
        import open3d

        info["open3d"] = open3d.__version__
    except Exception:  # noqa: BLE001 - reported, the Open3D rows then carry the error
        info["open3d"] = None
    try:
        root = Path(__file__).resolve().parents[1]
        info["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                                            text=True, timeout=10).stdout.strip() or None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        info["git_dirty"] = bool(dirty)
    except Exception:  # noqa: BLE001
        info["git_commit"] = None
    return info


# ---------------------------------------------------------------------------------------------
# One scene


def _finite(x):
    return x if isinstance(x, (int, float)) and math.isfinite(x) else None


def evaluate(T, pair) -> dict:
    gt = pair.T_target_source
    pts = pair.source.means[pair.source_in_overlap].double()
    re = metrics.rotation_error_deg(T.R, gt.R)
    te = metrics.translation_error_pct(T, gt, pts, pair.target.robust_extent())
    se = metrics.scale_error_pct(T, gt)
    ok = all(math.isfinite(v) for v in (re, te, se))
    return {"re_deg": re, "te_pct": te, "se_pct": se, "raw_t_err": metrics.raw_translation_error(T, gt),
            "success": bool(ok and re < RE_MAX_DEG and te < TE_MAX_PCT)}


def failed_row(error: str, seconds: float) -> dict:
    return {"re_deg": math.inf, "te_pct": math.inf, "se_pct": math.inf, "raw_t_err": math.inf,
            "success": False, "seconds": seconds, "error": error}


def lifted_pair(pair):
    """The plain pair with xfeat features lifted onto both maps from rendered views. -> (pair, seconds)"""
    from siren_ns.registration.lift import LiftConfig, lift_features

    t0 = time.perf_counter()
    maps = [lift_features(m, LiftConfig()) for m in (pair.source, pair.target)]
    return dataclasses.replace(pair, source=maps[0], target=maps[1]), time.perf_counter() - t0


STREAM_STRIDE = 1000
"""Stream k of a pair of scene seed s registers with `CoarseConfig.seed` = s + k·STREAM_STRIDE."""


def run_ours(name: str, pair, seed: int) -> dict:
    cfg = dataclasses.replace(OURS[name], seed=seed)
    t0 = time.perf_counter()
    try:
        res = register_pair(pair.source, pair.target, cfg, fine=FineConfig() if name in WITH_FINE else None)
    except Exception as exc:  # noqa: BLE001 - a benchmark records every failure and goes on
        row = failed_row(f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)
        row.update(trusted=False, reason=row["error"])
        return row
    row = evaluate(res.T_target_source, pair)
    row.update(seconds=res.seconds.get("total", time.perf_counter() - t0), error=None, trusted=bool(res.trusted),
               reason=res.reason, rule=res.rule, stage_seconds=res.seconds, counts=res.counts,
               support={k: (float(v) if isinstance(v, (int, float, bool)) else v) for k, v in res.support.items()},
               s_est=res.T_target_source.s, route=res.route,
               routes={n: {"trusted": r["trusted"], "support": r["support"]} for n, r in res.routes.items()})
    return row


def subsample(gmap, cap: int, seed: int):
    """All centres (float64) and colours in [0, 1], a seeded random subset of at most `cap`."""
    xyz, rgb = gmap.means.double(), sh_to_rgb(gmap.sh_dc).clamp(0, 1).double()
    if len(xyz) > cap:
        idx = torch.randperm(len(xyz), generator=torch.Generator().manual_seed(seed))[:cap].sort().values
        xyz, rgb = xyz[idx], rgb[idx]
    return xyz.numpy(), rgb.numpy()


def run_baselines(names: list[str], pair, seed: int, cap: int) -> dict[str, dict]:
    base = [m for m in OPEN3D_BASE if m in names or m + TRUE_SCALE in names]
    if not base:
        return {}
    want_true = any(n.endswith(TRUE_SCALE) for n in names)
    t0 = time.perf_counter()
    try:
        from siren_ns.bench.baselines import run_open3d_baselines

        sx, sc = subsample(pair.source, cap, seed * 2 + 0)
        tx, tc = subsample(pair.target, cap, seed * 2 + 1)
        results = run_open3d_baselines(sx, sc, tx, tc, seed=seed, methods=base,
                                       true_scale=pair.T_target_source.s if want_true else None)
    except Exception as exc:  # noqa: BLE001
        err = f"{type(exc).__name__}: {exc}"
        return {n: failed_row(err, time.perf_counter() - t0) for n in names}
    out = {}
    for r in results:
        if r.name not in names:
            continue
        if r.error is not None:
            row = failed_row(r.error, r.seconds)
        else:
            row = evaluate(r.T_target_source, pair)
            row.update(seconds=r.seconds, error=None)
        row.update(fitness=r.fitness, inlier_rmse=r.inlier_rmse, s_est=r.T_target_source.s if r.error is None else None)
        out[r.name] = row
    for n in names:  # a method the baselines module did not answer for
        out.setdefault(n, failed_row("no result returned", 0.0))
    return out


def make_pair(suite: str, seed: int, n_gaussians: int | None, overlap: float | None = None):
    plain = suite.endswith(PLAIN)
    cfg = SUITES[suite.removesuffix(PLAIN)](seed)
    if n_gaussians is not None:
        cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=n_gaussians))
    if overlap is not None:
        cfg = dataclasses.replace(cfg, overlap=overlap)
    pair = make_registration_pair(cfg)
    if plain:
        pair = dataclasses.replace(pair, source=pair.source.without_features(), target=pair.target.without_features())
    return pair, cfg


# ---------------------------------------------------------------------------------------------
# Aggregation and output


def _median(xs):
    return statistics.median(xs) if xs else None


def aggregate(rows: list[dict]) -> dict:
    n = len(rows)
    agg = {"runs": n, "successes": sum(r["success"] for r in rows),
           "errors": sum(r.get("error") is not None for r in rows)}
    agg["success_rate"] = agg["successes"] / n if n else None
    for key in ("re_deg", "te_pct", "se_pct", "seconds"):
        agg["median_" + key] = _median([r[key] for r in rows])
    if rows and "trusted" in rows[0]:
        agg["trusted"] = sum(r["trusted"] for r in rows)
        agg["trusted_and_success"] = sum(r["trusted"] and r["success"] for r in rows)
        agg["false_accepts"] = sum(r["trusted"] and not r["success"] for r in rows)
        agg["false_refusals"] = sum((not r["trusted"]) and r["success"] for r in rows)
    return agg


def _fmt(x, digits=2):
    if x is None:
        return "—"
    if isinstance(x, float) and math.isinf(x):
        return "∞"
    return f"{x:.{digits}f}"


def suite_table(suite: str, methods: list[str], aggs: dict[str, dict]) -> str:
    lines = [f"### Suite `{suite}`", "",
             "| method | success | median RE ° | median TE % | median SE % | median time s | trusted | false accepts |",
             "|---|---|---|---|---|---|---|---|"]
    for m in methods:
        a = aggs.get(m)
        if not a or not a["runs"]:
            continue
        succ = f"{a['successes']}/{a['runs']} ({100 * a['success_rate']:.0f} %)"
        if a["errors"]:
            succ += f", {a['errors']} err"
        trusted = f"{a['trusted']}/{a['runs']}" if "trusted" in a else "—"
        fa = f"{a['false_accepts']}" if "false_accepts" in a else "—"
        lines.append(f"| {m} | {succ} | {_fmt(a['median_re_deg'], 3)} | {_fmt(a['median_te_pct'], 3)} | "
                     f"{_fmt(a['median_se_pct'], 3)} | {_fmt(a['median_seconds'], 2)} | {trusted} | {fa} |")
    return "\n".join(lines)


def header(info: dict, args, seeds: list[int], methods: list[str]) -> str:
    dirty = " (uncommitted changes)" if info.get("git_dirty") else ""
    k = args.streams
    streams = f"; {k} streams per pair, seed + {STREAM_STRIDE}·k for k < {k}" if k > 1 else ""
    return "\n".join([
        "## Coarse registration benchmark (`scripts/bench_coarse.py`)", "",
        f"Machine: {info['cpu_model']}, {info['cpu_count']} CPU cores (os.cpu_count), torch threads "
        f"{info['torch_threads']}, torch {info['torch']}, open3d {info['open3d']}, Python {info['python']}; "
        f"commit {(info.get('git_commit') or '?')[:10]}{dirty}.",
        f"Settings: seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} per suite), suites {', '.join(args.suites)}, "
        f"scene n_gaussians {args.n_gaussians or 'suite default'}; ours: `register_pair` with CoarseConfig defaults "
        f"(seed = scene seed{streams}); Open3D: all Gaussian centres + SH-DC colours of each map (floaters "
        f"included, no opacity filter), seeded subsample to ≤ {args.max_points} points per cloud.",
        f"Metrics: RE geodesic rotation error; TE RMS over the source's overlap Gaussians of ‖T̂x − Tx‖ / target "
        f"robust extent; SE |ŝ/s − 1|; success = RE < {RE_MAX_DEG:g}° and TE < {TE_MAX_PCT:g} %; medians over all "
        f"runs, a failed run (error/refusal) counted as ∞; time = wall time of the method (ours: "
        f"`seconds['total']`, lifting excluded); trusted = ours' own trust decision (correspondence support and "
        f"depth agreement); false accepts = trusted but not a success.",
    ])


def refusal_section(rows: dict[str, list[dict]], method: str = REFUSAL_METHOD) -> str:
    if not rows:
        return ""
    lines = ["### Refusals (disjoint crops, overlap 0)", "",
             f"{method} on pairs with `overlap=0.0` (no object in both maps): every trusted result is a "
             f"false accept.", "",
             "| suite | runs | trusted (wrong) | refused | errors (refusal by exception) |", "|---|---|---|---|---|"]
    for suite, rs in rows.items():
        t = sum(r["trusted"] for r in rs)
        e = sum(r.get("error") is not None for r in rs)
        lines.append(f"| {suite} | {len(rs)} | {t} | {len(rs) - t} | {e} |")
    return "\n".join(lines)


def _json_safe(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, torch.Tensor):
        return _json_safe(x.tolist())
    return x


# ---------------------------------------------------------------------------------------------


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--suites", nargs="+", default=list(SUITES), choices=list(SUITES) + [s + PLAIN for s in SUITES])
    p.add_argument("--seeds", type=int, default=20, help="number of seeds per suite")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--streams", type=int, default=1,
                   help="register each pair this many times, CoarseConfig.seed = seed + STREAM_STRIDE·k: on pairs "
                        "whose RANSAC draws decide the outcome, one stream per seed says little")
    p.add_argument("--methods", nargs="+", default=list(ALL_METHODS), choices=list(ALL_METHODS), metavar="METHOD",
                   help=f"subset of: {', '.join(ALL_METHODS)}")
    p.add_argument("--n-gaussians", type=int, default=None, help="override scene.n_gaussians (smaller, faster scenes)")
    p.add_argument("--max-points", type=int, default=30_000,
                   help="cap on each Open3D input cloud (seeded subsample); ours caps its filtered Gaussians alike")
    p.add_argument("--refusal-method", default=REFUSAL_METHOD, metavar="METHOD",
                   help="our method of the overlap-0 refusal check (one of --methods' names of ours)")
    p.add_argument("--refusal-seeds", type=int, default=None,
                   help=f"seeds of the overlap-0 refusal check per suite ({REFUSAL_METHOD}); default min(seeds, 10), "
                        f"0 = skip")
    p.add_argument("--json", type=Path, default=None, help="write per-run rows and aggregates here (atomically)")
    p.add_argument("--markdown", type=Path, default=None, help="write the tables here")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error("--seeds must be at least 1")
    if args.refusal_method not in OURS:
        p.error(f"--refusal-method must be one of {', '.join(OURS)}")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    n_ref = min(args.seeds, 10) if args.refusal_seeds is None else args.refusal_seeds
    methods = [m for m in ALL_METHODS if m in args.methods]
    ours = [m for m in methods if m in OURS]
    o3d_names = [m for m in methods if m in OPEN3D]
    info = machine()
    print(header(info, args, seeds, methods).replace("\n\n", "\n"), flush=True)

    t_start = time.perf_counter()
    rows: list[dict] = []
    refusals: dict[str, list[dict]] = {}
    result: dict = {}

    def snapshot(complete: bool) -> dict:
        aggs = {s: {m: aggregate([r for r in rows if r["suite"] == s and r["method"] == m]) for m in methods}
                for s in args.suites}
        md = [header(info, args, seeds, methods), ""]
        for s in args.suites:
            md += [suite_table(s, methods, aggs[s]), ""]
        if refusals:
            md += [refusal_section(refusals, args.refusal_method), ""]
        wall = time.perf_counter() - t_start
        md.append(f"Total wall time: {wall / 60:.1f} min.")
        result.clear()
        result.update(complete=complete, wall_seconds=wall, machine=info,
                      settings={"suites": args.suites, "seeds": seeds, "methods": methods,
                                "n_gaussians": args.n_gaussians, "max_points": args.max_points,
                                "refusal_seeds": n_ref, "refusal_method": args.refusal_method,
                                "streams": args.streams,
                                "success": {"re_deg_lt": RE_MAX_DEG, "te_pct_lt": TE_MAX_PCT}},
                      aggregates=aggs, runs=rows, refusals=refusals, markdown="\n".join(md))
        if args.json is not None:
            write_text_atomic(args.json, json.dumps(_json_safe(result), indent=1))
        return result

    def log(suite, seed, name, row, extra=""):
        tr = ""
        if "trusted" in row:
            tr = " trusted" if row["trusted"] else " refused"
        err = f"  ERROR {row['error'][:160]}" if row.get("error") else ""
        print(f"[{suite} seed {seed:2d}] {name:38s} RE {_fmt(row['re_deg'], 3):>8s}°  TE {_fmt(row['te_pct'], 3):>8s}%  "
              f"SE {_fmt(row['se_pct'], 3):>8s}%  {row['seconds']:6.2f}s  {'OK  ' if row['success'] else 'FAIL'}"
              f"{tr}{extra}{err}", flush=True)

    for suite in args.suites:
        for seed in seeds:
            t0 = time.perf_counter()
            try:
                pair, _ = make_pair(suite, seed, args.n_gaussians)
            except Exception as exc:  # noqa: BLE001 - every method fails on this scene
                err = f"scene generation: {type(exc).__name__}: {exc}"
                for m in methods:
                    row = failed_row(err, 0.0)
                    if m in OURS:
                        row.update(trusted=False, reason=err)
                    rows.append({"suite": suite, "seed": seed, "method": m, **row})
                    log(suite, seed, m, row)
                continue
            print(f"[{suite} seed {seed:2d}] pair: source {len(pair.source)} Gaussians "
                  f"({int(pair.source_in_overlap.sum())} in overlap), target {len(pair.target)}, true scale "
                  f"{pair.T_target_source.s:.3f} ({time.perf_counter() - t0:.1f}s)", flush=True)
            lifted = None
            for m in ours:
                run_on, lift_s = pair, None
                if suite.endswith(PLAIN) and OURS[m].route != "geometric":
                    if lifted is None:
                        lifted = lifted_pair(pair)
                        print(f"[{suite} seed {seed:2d}] lifted xfeat features onto both maps in {lifted[1]:.1f}s",
                              flush=True)
                    run_on, lift_s = lifted
                for k in range(args.streams):
                    row = run_ours(m, run_on, seed + STREAM_STRIDE * k)
                    row["lift_seconds"] = lift_s
                    rows.append({"suite": suite, "seed": seed, "stream": k, "method": m, **row})
                    log(suite, seed, m, row, f"  stream {k}" if args.streams > 1 else "")
            if o3d_names:
                for m, row in run_baselines(o3d_names, pair, seed, args.max_points).items():
                    rows.append({"suite": suite, "seed": seed, "method": m, **row})
                    log(suite, seed, m, row)
            snapshot(complete=False)

    for suite in args.suites:
        if n_ref <= 0:
            break
        refusals[suite] = []
        for seed in seeds[:n_ref]:
            try:
                pair, _ = make_pair(suite, seed, args.n_gaussians, overlap=0.0)
                if suite.endswith(PLAIN):
                    pair = lifted_pair(pair)[0]
                row = run_ours(args.refusal_method, pair, seed)
            except Exception as exc:  # noqa: BLE001
                row = failed_row(f"scene generation: {type(exc).__name__}: {exc}", 0.0)
                row.update(trusted=False, reason=row["error"])
            row = {"suite": suite, "seed": seed, "method": args.refusal_method, "overlap": 0.0,
                   "trusted": row["trusted"], "reason": row.get("reason"), "error": row.get("error"),
                   "seconds": row["seconds"], "support": row.get("support"), "s_est": row.get("s_est")}
            refusals[suite].append(row)
            print(f"[{suite} seed {seed:2d}] refusal check (overlap 0) {args.refusal_method}: "
                  f"{'TRUSTED (false accept)' if row['trusted'] else 'refused'}  {row['seconds']:.2f}s  "
                  f"({(row['reason'] or '')[:140]})", flush=True)
        snapshot(complete=False)

    out = snapshot(complete=True)
    print("\n" + out["markdown"], flush=True)
    if args.markdown is not None:
        write_text_atomic(args.markdown, out["markdown"] + "\n")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
