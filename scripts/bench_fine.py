#!/usr/bin/env python
"""Fine-stage benchmark (issue 9): coarse vs coarse + fine, the ablation grid, and the fine stage's basin.

    .venv/bin/python scripts/bench_fine.py --suites easy hard --seeds 2 --fox bench_out/fox_pairs/split \
        --json bench_out/fine.json --markdown bench_out/fine.md

Rows, one run, same pairs:
- "ablation": SIREN-NR and SIREN-R (the default auto route), each coarse only and with the fine stage (default
  FineConfig): RE/TE/SE, trusted, seconds per stage.
- "basin": the coarse result moved by a known error (rotated about the overlap's centre, or shifted), then the
  fine stage alone with each solver (`--solvers`): where it brings the transform back to, whether it confirms it.
Pairs: generated suites (`siren_ns.bench.pairs`) and real fox pairs (`scripts/make_fox_pairs.py`; their
ground truth is in the runs' data frames, moved into the model frames here).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.geometry import metrics
from siren_ns.geometry.sim3 import Sim3
from siren_ns.io.atomic import write_text_atomic
from siren_ns.geometry.axis_angle import axis_angle_to_rotmat
from siren_ns.registration.fine import FineConfig, overlap_points, refine
from siren_ns.registration.local_features import LocalFeatureConfig
from siren_ns.registration.pipeline import CoarseConfig, RegistrationError, register_pair

STARTS = {"truth": (0.0, 0.0), "rot 1°": (1.0, 0.0), "rot 3°": (3.0, 0.0), "rot 10°": (10.0, 0.0), "shift 2 %": (0.0, 0.02),
          "shift 5 %": (0.0, 0.05)}
"""Errors put onto the coarse result for the basin rows: (degrees about the overlap's centre, shift as a fraction
of the target's extent); "truth" starts at the ground truth instead, so that its first update is the bias of the
fine stage's residual on these maps."""


def _errors(T, T_true, source, target) -> dict:
    return metrics.registration_errors(T, T_true, source.means.double(), target.robust_extent())


def _pairs(args) -> list[tuple[str, object, object, Sim3, tuple]]:
    """(name, source, target, ground truth, training cameras (source's, target's) as ns-siren-register reads them)"""
    out = []
    for suite in args.suites:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            p = make_registration_pair(SUITES[suite](seed))
            out.append((f"{suite}-{seed}", p.source, p.target, p.T_target_source, (None, None)))
    for folder in args.fox:
        from siren_ns.bench.fox_pairs import read_pair, training_cameras
        from siren_ns.io import read_map
        from siren_ns.geometry.frames import in_model_frames

        pair = read_pair(folder)
        s, t = read_map(pair.source_config), read_map(pair.target_config)
        cams = (None, None) if args.planned_views else training_cameras(pair)
        out.append((f"fox-{Path(folder).name}", s, t, in_model_frames(pair.T_target_source, s.extra, t.extra), cams))
    return out


def _moved(T: Sim3, centre: torch.Tensor, deg: float, shift: float, ext: float) -> Sim3:
    axis = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64), dim=0)
    R = axis_angle_to_rotmat(axis * math.radians(deg))
    return Sim3(1.0, R, centre - R @ centre + shift * ext * axis) @ T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suites", nargs="*", default=["easy", "hard"])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--fox", nargs="*", default=[], help="fox pair folders (scripts/make_fox_pairs.py)")
    ap.add_argument("--solvers", nargs="*", default=["depth", "photometric"],
                    help="fine solvers of the basin rows: depth, photometric, sfm (sfm uses SIFT)")
    starts = str(list(STARTS)).replace("%", "%%")  # argparse %-formats help strings ("shift 2 %")
    ap.add_argument("--starts", nargs="*", default=list(STARTS), help=f"basin starts, of {starts}")
    ap.add_argument("--no-ablation", action="store_true")
    ap.add_argument("--coarse-route", default="auto", help="the coarse route of the basin rows' start (auto, "
                    "semantic: a machine without open3d)")
    ap.add_argument("--device", default="cpu", help="registration's and renders' device (cpu, cuda)")
    ap.add_argument("--planned-views", action="store_true",
                    help="give the fine stage no training cameras (its poses are then planned around the overlap)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--markdown", type=Path)
    args = ap.parse_args()
    machine = f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads"
    rows = []

    def emit(row):
        rows.append(row)
        print(json.dumps(row, default=str), flush=True)

    for name, source, target, T_true, training in _pairs(args):
        coarse_T = None
        if not args.no_ablation:
            for method in ("nr", "r"):
                for with_fine in (False, True):
                    label = f"SIREN-{method.upper()}" + (" + fine" if with_fine else "")
                    t0 = time.perf_counter()
                    try:
                        res = register_pair(source, target, CoarseConfig(method=method, device=args.device),
                                            fine=FineConfig(device=args.device) if with_fine else None,
                                            training=training)
                    except RegistrationError as e:
                        emit({"kind": "ablation", "pair": name, "method": label, "error": str(e)})
                        continue
                    if method == "r" and not with_fine:
                        coarse_T = res.T_target_source
                    row = {"kind": "ablation", "pair": name, "method": label, "trusted": res.trusted,
                           "route": res.route, **_errors(res.T_target_source, T_true, source, target),
                           "seconds": {k: round(v, 2) for k, v in res.seconds.items()},
                           "wall_s": time.perf_counter() - t0}
                    if res.fine:
                        row.update(refined=res.fine["refined"], confirmed=res.fine["confirmed"],
                                   render_agreement=res.fine["render_agreement"], fine_reason=res.fine["reason"])
                    emit(row)
        if coarse_T is None:
            coarse_T = register_pair(source, target, CoarseConfig(route=args.coarse_route, device=args.device)
                                     ).T_target_source
        ext = target.robust_extent()
        centre = overlap_points(source, target, coarse_T, 0.02 * ext, 0.3).mean(0)
        for start in args.starts:
            deg, shift = STARTS[start]
            T0 = T_true if start == "truth" else _moved(coarse_T, centre, deg, shift, ext)
            for solver in args.solvers:
                cfg = FineConfig(solver=solver, rounds=4, device=args.device,
                                 features=LocalFeatureConfig(method="sift" if solver == "sfm" else "flow"))
                t0 = time.perf_counter()
                r = refine(source, target, T0, cfg, training=training)
                first = r.rounds[0] if r.rounds else {}
                emit({"kind": "basin", "pair": name, "start": start, "solver": solver,
                      "start_errors": _errors(T0, T_true, source, target),
                      **_errors(r.T_target_source, T_true, source, target), "refined": r.refined,
                      "confirmed": r.confirmed, "render_agreement": r.render_agreement, "views": r.views.get("from"),
                      "first_update_deg": first.get("update_deg"), "first_inliers": first.get("inliers"),
                      "seconds": time.perf_counter() - t0, "reason": r.reason})

    md = [f"Machine: {machine}.", "", "| pair | method | RE ° | TE % | SE % | trusted | fine | seconds (coarse + fine) |",
          "|---|---|---:|---:|---:|---|---|---:|"]
    for r in rows:
        if r["kind"] != "ablation":
            continue
        if "error" in r:
            md.append(f"| {r['pair']} | {r['method']} | — | — | — | refused | | |")
            continue
        fine = ("—" if "refined" not in r else ("refined" if r["refined"] else "kept") + (", confirmed" if r["confirmed"]
                else ", not confirmed") + f" ({r['render_agreement']:.0%})")
        md.append(f"| {r['pair']} | {r['method']} | {r['RE_deg']:.3f} | {r['TE_pct']:.3f} | {r['SE_pct']:.3f} | "
                  f"{r['trusted']} | {fine} | {r['seconds'].get('total', 0):.1f} |")
    md += ["", "| pair | start | solver | views | start RE ° / TE % | first update ° | RE ° | TE % | SE % | refined | "
           "confirmed | seconds |", "|---|---|---|---|---|---:|---:|---:|---:|---|---|---:|"]
    for r in rows:
        if r["kind"] == "basin":
            se = r["start_errors"]
            first = "—" if r["first_update_deg"] is None else f"{r['first_update_deg']:.3f}"
            md.append(f"| {r['pair']} | {r['start']} | {r['solver']} | {r['views']} | {se['RE_deg']:.2f} / "
                      f"{se['TE_pct']:.2f} | {first} | {r['RE_deg']:.3f} | {r['TE_pct']:.3f} | {r['SE_pct']:.3f} | {r['refined']} | {r['confirmed']} | "
                      f"{r['seconds']:.1f} |")
    text = "\n".join(md)
    print(text)
    if args.json:
        write_text_atomic(args.json, json.dumps({"machine": machine, "rows": rows}, indent=1, default=str))
    if args.markdown:
        write_text_atomic(args.markdown, text + "\n")


if __name__ == "__main__":
    sys.exit(main())
