"""Calibrate the trust decision: its two signals for correct and for wrong transforms of the same map pairs.

For each pair with a known T_target_source, the correspondence support (inlier fraction and voxel coverage
of the route's own pairs) and the depth agreement (both maps rendered from shared views of the overlap) are
evaluated at the true transform and at wrong ones: the truth rotated about the overlap's centre by a few
degrees up to 180°, shifted by fractions of the target's extent, scaled, and the source map mirrored.

    .venv/bin/python scripts/calibrate_trust.py --suites easy hard --seeds 3 --json bench_out/trust.json
    .venv/bin/python scripts/calibrate_trust.py --fox-pairs bench_out/fox_pairs/split/pair.json --lifted
    .venv/bin/python scripts/calibrate_trust.py --render-pairs SOURCE TARGET GT.json [SOURCE TARGET GT.json ...]

--render-pairs: the fine stage's evidence, the render agreement (`fine.render_agreement`), at the truth and the
wrong transforms, with the poses planned around the overlap and at the maps' training cameras (where they
have any): SOURCE and TARGET are maps as `ns-siren-register` reads them, GT.json its --gt-transform.

A wrong transform is one with RE ≥ 1° or TE ≥ 1 % (the benchmarks' failure); the output says, per signal,
the range over correct and over wrong transforms, so the thresholds' margins can be read off.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair, mirrored
from siren_ns.gaussians import GaussianMap
from siren_ns.geometry import metrics
from siren_ns.geometry.axis_angle import axis_angle_to_rotmat
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration import pipeline as P
from siren_ns.registration.ransac import support
from siren_ns.registration.verify import depth_agreement


def perturbations(T: Sim3, centre: torch.Tensor, extent: float, g: torch.Generator) -> list[tuple[str, Sim3]]:
    """Wrong transforms around the truth: rotations about `centre` (target frame), shifts, scalings."""
    out = [("true", T)]
    for deg in (0.3, 1, 2, 5, 10, 30, 90, 180):
        R = axis_angle_to_rotmat(torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=torch.float64), dim=0)
                                 * math.radians(deg))
        about = Sim3(1.0, R, centre - R @ centre)
        out.append((f"rot{deg}", about @ T))
    for frac in (0.003, 0.01, 0.02, 0.05, 0.1, 0.25):
        d = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=torch.float64), dim=0) * frac * extent
        out.append((f"shift{frac}", Sim3(1.0, torch.eye(3, dtype=torch.float64), d) @ T))
    for f in (1.02, 1.05, 1.2):
        out.append((f"scale{f}", Sim3(f, torch.eye(3, dtype=torch.float64), centre * (1 - f)) @ T))
    return out


def signals(source, target, T, pairs, cfg: P.CoarseConfig, ext_t) -> dict:
    """The trust signals of T: the correspondence support and the depth agreement around its agreeing pairs."""
    inl, cov, frac = support(T, pairs.p, pairs.q, cfg.ransac.inlier_threshold * ext_t, cfg.ransac.coverage_voxel * ext_t)
    t = time.perf_counter()
    da = depth_agreement(source, target, T, pairs.q[inl], cfg.verify, ext_t)
    return {"inlier_fraction": float(inl.double().mean()), "coverage_fraction": frac, "coverage_voxels": cov,
            "depth_agreement": da.agreement, "depth_pixels": da.pixels, "depth_median_difference": da.median_difference,
            "verify_seconds": time.perf_counter() - t}


def route_pairs(source, target, cfg: P.CoarseConfig, route: str):
    g = torch.Generator().manual_seed(cfg.seed)
    cand_s, cand_t = P.prefilter(source, cfg.extract, g), P.prefilter(target, cfg.extract, g)
    if route == "semantic":
        return P._semantic(source, target, cand_s, cand_t, cfg, g, None)[0]
    return P._geometric(source, target, cand_s, cand_t, cfg, g)


def evaluate(name: str, source: GaussianMap, target: GaussianMap, T_true: Sim3, cfg: P.CoarseConfig,
             routes: list[str], seed: int, disjoint: tuple[GaussianMap, GaussianMap] | None = None) -> list[dict]:
    """Signals at the truth and at wrong transforms; `disjoint`: (source, target) maps with no overlap."""
    ext_t = target.robust_extent()
    rows = []
    g = torch.Generator().manual_seed(seed)
    moved = T_true.apply(source.means.double())
    lo, hi = target.robust_box()
    inside = ((moved >= lo.double()) & (moved <= hi.double())).all(-1)
    centre = moved[inside].mean(0) if inside.sum() > 10 else moved.mean(0)
    for route in routes:
        if route == "semantic" and (source.features is None or target.features is None):
            continue
        pairs = route_pairs(source, target, cfg, route)
        for label, T in perturbations(T_true, centre, ext_t, g):
            re = metrics.rotation_error_deg(T.R, T_true.R)
            te = metrics.translation_error_pct(T, T_true, source.means, ext_t)
            row = {"pair": name, "route": route, "case": label, "RE": re, "TE": te,
                   "correct": re < 1 and te < 1, **signals(source, target, T, pairs, cfg, ext_t)}
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    # The pipeline's own answers where no answer is right: the source mirrored, and (synthetic) disjoint crops.
    wrong_inputs = [("mirrored-source", mirrored(source), target)] + ([("disjoint", *disjoint)] if disjoint else [])
    for label, src, target in wrong_inputs:
        ext_t = target.robust_extent()
        for route in routes:
            if route == "semantic" and (src.features is None or target.features is None):
                continue
            quick = replace(cfg, route=route, verify=replace(cfg.verify, enabled=False))
            try:
                res = P.register_pair(src, target, quick)
            except P.RegistrationError as e:
                print(json.dumps({"pair": name, "case": label, "route": route, "refused": str(e)}), flush=True)
                continue
            pairs = route_pairs(src, target, cfg, route)
            row = {"pair": name, "route": route, "case": f"{label}, pipeline", "RE": float("nan"), "TE": float("nan"),
                   "correct": False, **signals(src, target, res.T_target_source, pairs, cfg, ext_t)}
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    return rows


def _range(xs) -> str:
    """min / median / max (count) of the finite values of xs."""
    x = torch.tensor([v for v in xs if math.isfinite(v)], dtype=torch.float64)
    return f"{x.min():.3f} / {x.median():.3f} / {x.max():.3f} ({len(x)})" if len(x) else "—"


def summarise(rows: list[dict]) -> str:
    """Per route and signal: its range over correct transforms, over wrong ones, and over the nearly right wrong
    ones (RE < 3° and TE < 3 %, where a threshold may reasonably fall either way)."""
    lines = ["| signal | route | correct: min / median / max | wrong: min / median / max | wrong, RE < 3° and TE < 3 % |",
             "|---|---|---|---|---|"]

    for route in sorted({r["route"] for r in rows if "inlier_fraction" in r and "case" in r}):
        rr = [r for r in rows if r["route"] == route and "inlier_fraction" in r]
        for sig in ("inlier_fraction", "coverage_fraction", "depth_agreement", "depth_median_difference"):
            ok = [r[sig] for r in rr if r["correct"]]
            bad = [r[sig] for r in rr if not r["correct"]]
            near = [r[sig] for r in rr if not r["correct"] and r["RE"] < 3 and r["TE"] < 3]
            lines.append(f"| {sig} | {route} | {_range(ok)} | {_range(bad)} | {_range(near)} |")
    return "\n".join(lines)


def load_fox_pair(path: Path) -> tuple[GaussianMap, GaussianMap, Sim3, str]:
    """(source, target, T_target_source between their model frames, name) of a scripts/make_fox_pairs.py pair."""
    from siren_ns.bench.fox_pairs import read_pair
    from siren_ns.io import read_map
    from siren_ns.geometry.frames import model_from_data

    pair = read_pair(path)
    src, tgt = read_map(pair.source_config), read_map(pair.target_config)
    M_src, M_tgt = (model_from_data(m.extra["dataparser_transforms"]) for m in (src, tgt))
    return src, tgt, M_tgt @ pair.T_target_source @ M_src.inverse(), f"fox-{pair.root.name}"


# The fine stage sees only near-right transforms (the coarse stage's): far wrong ones render nothing alike.
RENDER_CASES = ("true", "rot1", "rot2", "rot5", "rot10", "shift0.01", "shift0.02", "shift0.05")


def render_signals(name: str, source_path: Path, target_path: Path, gt_path: Path, seed: int = 0,
                   kinds: tuple[str, ...] = ("plan", "cameras")) -> list[dict]:
    """`fine.render_agreement` of the truth and of wrong transforms (`perturbations`), for each kind of view."""
    from siren_ns.cli.register import _read_ground_truth
    from siren_ns.geometry.frames import in_model_frames
    from siren_ns.io import read_map
    from siren_ns.io.training_cameras import map_training_cameras
    from siren_ns.registration.fine import FineConfig, refine

    source, target = read_map(source_path), read_map(target_path)
    frame, T_true = _read_ground_truth(gt_path)
    if frame == "data":
        T_true = in_model_frames(T_true, source.extra, target.extra)
    training = (map_training_cameras(source_path)[0], map_training_cameras(target_path)[0])
    ext_t = target.robust_extent()
    moved = T_true.apply(source.means.double())
    lo, hi = target.robust_box()
    inside = ((moved >= lo.double()) & (moved <= hi.double())).all(-1)
    centre = moved[inside].mean(0) if inside.sum() > 10 else moved.mean(0)
    rows = []
    for label, T in perturbations(T_true, centre, ext_t, torch.Generator().manual_seed(seed)):
        if label not in RENDER_CASES:
            continue
        re = metrics.rotation_error_deg(T.R, T_true.R)
        te = metrics.translation_error_pct(T, T_true, source.means, ext_t)
        row = {"pair": name, "case": label, "RE": re, "TE": te, "correct": re < 1 and te < 1}
        for views in kinds:
            if views == "cameras" and training == (None, None):
                continue
            fr = refine(source, target, T, FineConfig(rounds=0, views_from=views), training=training)
            row[f"render_agreement_{views}"] = fr.render_agreement
            row[f"kept_{views}"] = fr.views.get("kept", 0)
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    return rows


def summarise_render(rows: list[dict]) -> str:
    lines = ["| views | correct: min / median / max | wrong: min / median / max | wrong, RE < 3° and TE < 3 % |",
             "|---|---|---|---|"]

    for views in ("plan", "cameras"):
        key = f"render_agreement_{views}"
        rr = [r for r in rows if key in r]
        lines.append(f"| {views} | {_range([r[key] for r in rr if r['correct']])} | "
                     f"{_range([r[key] for r in rr if not r['correct']])} | "
                     f"{_range([r[key] for r in rr if not r['correct'] and r['RE'] < 3 and r['TE'] < 3])} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", nargs="*", default=[], choices=sorted(SUITES))
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--plain", action="store_true", help="also drop the synthetic maps' features (geometric only)")
    ap.add_argument("--fox-pairs", nargs="*", type=Path, default=[],
                    help="pair.json files of scripts/make_fox_pairs.py (runs + ground truth)")
    ap.add_argument("--lifted", action="store_true", help="also lift xfeat features onto both fox maps (plain maps)")
    ap.add_argument("--render-pairs", nargs="*", type=Path, default=[],
                    help="SOURCE TARGET GT triples: the fine stage's render agreement at right and wrong transforms")
    ap.add_argument("--render-views", nargs="*", default=["plan", "cameras"], choices=["plan", "cameras"],
                    help="--render-pairs: the fine stage's poses to compare (FineConfig.views_from)")
    ap.add_argument("--routes", nargs="*", default=["semantic", "geometric"])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(2)
    cfg = P.CoarseConfig()
    rows = []
    for suite in args.suites:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            pair = make_registration_pair(SUITES[suite](seed))
            apart = make_registration_pair(replace(SUITES[suite](seed), overlap=0.0))
            maps = [pair.source, pair.target, apart.source, apart.target]
            if args.plain:
                maps = [m.without_features() for m in maps]
            rows += evaluate(f"{suite}{'-plain' if args.plain else ''}-{seed}", maps[0], maps[1], pair.T_target_source,
                             cfg, args.routes, seed, disjoint=(maps[2], maps[3]))
    for pj in args.fox_pairs:
        source, target, T_true, name = load_fox_pair(pj)
        rows += evaluate(name, source, target, T_true, cfg, args.routes, 0)
        if args.lifted:
            from siren_ns.registration.lift import LiftConfig, lift_features

            lifted = [lift_features(m.without_features(), LiftConfig()) for m in (source, target)]
            rows += evaluate(f"{name}-lifted", *lifted, T_true, cfg, ["semantic"], 0)
    if len(args.render_pairs) % 3:
        ap.error("--render-pairs takes SOURCE TARGET GT triples")
    render_rows = []
    for k in range(0, len(args.render_pairs), 3):
        src, tgt, gt = args.render_pairs[k : k + 3]
        render_rows += render_signals(f"{src.parent.name}/{src.name}", src, tgt, gt, kinds=tuple(args.render_views))
    summary = summarise(rows) if rows else ""
    if render_rows:
        summary += ("\n\n" if summary else "") + summarise_render(render_rows)
    print(summary)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows + render_rows, "summary": summary}, indent=1, default=str))


if __name__ == "__main__":
    main()
