#!/usr/bin/env python
"""Registration of real map pairs (scripts/make_fox_pairs.py): every route of ours and Open3D, same maps, one run.

    .venv/bin/python scripts/bench_real_pairs.py bench_out/fox_pairs/split bench_out/fox_pairs/shared14 \
        --json bench_out/real_pairs.json --markdown bench_out/real_pairs.md

Rows per pair:
  baked      the two semantic-splatfacto runs (features ψ(μ) from their checkpoints), auto route
  SIREN-NR   the same, semantic route, closed form on all pairs
  semantic   the same, semantic route alone
  geometric  the same maps, FPFH route alone (no features used)
  lifted     the source as its plain .ply (features dropped): xfeat features lifted onto it from rendered
             views, as ns-siren-register does, then auto
  ... + fine  the same with the fine stage after it (default: depth solver on dense flow; "fine (sfm)":
             SIFT keypoints and pycolmap's structure from motion, the paper's route; "fine (SIFT)", "fine
             (XFeat+LighterGlue)": those keypoints and matches, depth solver)
  open3d-classical-pipeline  Open3D on the Gaussian centres and colours (normalised by each map's extent)
RE/TE/SE are scored against the ground truth between the runs' model frames (the data-frame Sim(3) of
pair.json composed with each run's dataparser transform); TE over the source map's Gaussians, in % of the
target's robust extent. Times are wall seconds on this machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from siren_ns.bench.fox_pairs import read_pair, training_cameras  # noqa: E402
from siren_ns.geometry import metrics  # noqa: E402
from siren_ns.geometry.sh_rotation import sh_to_rgb  # noqa: E402
from siren_ns.io import read_map  # noqa: E402
from siren_ns.io.atomic import write_text_atomic  # noqa: E402
from siren_ns.geometry.sim3 import Sim3  # noqa: E402
from siren_ns.registration.fine import FineConfig  # noqa: E402
from siren_ns.geometry.frames import in_model_frames  # noqa: E402
from siren_ns.registration.lift import LiftConfig, lift_features  # noqa: E402
from siren_ns.registration.local_features import LocalFeatureConfig  # noqa: E402
from siren_ns.registration.pipeline import CoarseConfig, RegistrationError, register_pair  # noqa: E402
from siren_ns.registration.verify import VerifyConfig  # noqa: E402

OURS = {
    "baked (auto)": CoarseConfig(),
    "SIREN-NR": CoarseConfig(route="semantic", method="nr"),
    "semantic": CoarseConfig(route="semantic"),
    "geometric": CoarseConfig(route="geometric"),
    "lifted (auto)": CoarseConfig(),
    "both lifted (auto)": CoarseConfig(),
    "semantic, free space at full detail": CoarseConfig(route="semantic", verify=VerifyConfig(free_space_lod_pixels=0)),
}
"""'lifted': the source's plain .ply lifted, the target's baked features; 'both lifted': both maps' features
dropped and lifted (what `ns-siren-register` does when any map of a run has none)."""

_SIFT = LocalFeatureConfig(method="sift")
FINE = {
    "baked (auto) + fine": ("baked (auto)", FineConfig()),
    "baked (auto) + fine (SIFT)": ("baked (auto)", FineConfig(features=_SIFT)),
    "baked (auto) + fine (XFeat+LighterGlue)": ("baked (auto)", FineConfig(features=LocalFeatureConfig(method="xfeat"))),
    "baked (auto) + fine (sfm)": ("baked (auto)", FineConfig(features=_SIFT, solver="sfm")),
    "semantic + fine": ("semantic", FineConfig()),
    "semantic, free space at full detail + fine": ("semantic, free space at full detail", FineConfig()),
    "SIREN-NR + fine": ("SIREN-NR", FineConfig()),
    "lifted (auto) + fine": ("lifted (auto)", FineConfig()),
    "both lifted (auto) + fine": ("both lifted (auto)", FineConfig()),
    "geometric + fine": ("geometric", FineConfig()),
}
"""Rows with the fine stage: (the coarse row they continue, the fine stage's settings)."""


def _errors(T, T_true, source, target) -> dict:
    return metrics.registration_errors(T, T_true, source.means.double(), target.robust_extent())


def run_pair(path: Path, methods: tuple[str, ...] = (), open3d: bool = True, device: str = "cpu",
             cameras: bool = True) -> list[dict]:
    pair = read_pair(path)
    source, target = read_map(pair.source_config), read_map(pair.target_config)
    # The runs' training cameras (the fine stage renders at them): for the baked rows and the lifted ones.
    training = {plain: training_cameras(pair, plain) if cameras else (None, None) for plain in (False, True)}
    T_true = in_model_frames(pair.T_target_source, source.extra, target.extra)
    rows = []
    lifted: dict[str, tuple] = {}  # a lifted map and its lifting seconds, lifted once for all rows

    def lift(name: str, gmap):
        if name not in lifted:
            t0 = time.perf_counter()
            lifted[name] = (lift_features(gmap, dataclasses.replace(LiftConfig(), encoder=target.encoder)),
                            time.perf_counter() - t0)
        return lifted[name]

    for name, (coarse_name, fine) in {**{n: (n, None) for n in OURS}, **FINE}.items():
        cfg, src, tgt, extra = dataclasses.replace(OURS[coarse_name], device=device), source, target, {}
        fine = None if fine is None else dataclasses.replace(fine, device=device)
        if methods and name not in methods:
            continue
        if "lifted" in name:
            if pair.source_plain_ply is None:
                continue
            src, extra["lift_seconds"] = lift("source", read_map(pair.source_plain_ply))
            if name.startswith("both"):
                tgt, seconds = lift("target", target.without_features())
                extra["lift_seconds"] += seconds
        t0 = time.perf_counter()
        try:
            res = register_pair(src, tgt, cfg, fine=fine, training=training["lifted" in name])
        except RegistrationError as e:
            rows.append({"pair": pair.root.name, "method": name, "error": str(e), **extra})
            print(json.dumps(rows[-1]), flush=True)
            continue
        rows.append({"pair": pair.root.name, "method": name, **_errors(res.T_target_source, T_true, source, target),
                     "trusted": res.trusted, "route": res.route, "reason": res.reason,
                     "seconds": res.seconds, "wall_seconds": time.perf_counter() - t0,
                     "routes": {k: {"trusted": v["trusted"], "support": v["support"]} for k, v in res.routes.items()},
                     # the figures the final verdict was taken on (depth agreement, free space, ...)
                     "support": {k: v for k, v in res.support.items() if isinstance(v, (int, float))},
                     **({"fine": {k: res.fine.get(k) for k in ("refined", "confirmed", "reason", "render_agreement")},
                         "coarse": _errors(Sim3.from_dict(res.fine["T_target_source_coarse"]), T_true, source, target)}
                        if res.fine else {}),
                     **extra})
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "routes"}, default=str), flush=True)
    if not open3d:
        return rows
    from siren_ns.bench.baselines import CLASSICAL_PIPELINE, run_open3d_baselines

    clouds = [(m.means.double().numpy(), sh_to_rgb(m.sh_dc).clamp(0, 1).double().numpy()) for m in (source, target)]
    for r in run_open3d_baselines(*clouds[0], *clouds[1], seed=0, methods=[CLASSICAL_PIPELINE]):
        row = {"pair": pair.root.name, "method": r.name, "seconds": {"total": r.seconds}}
        row.update(_errors(r.T_target_source, T_true, source, target) if r.error is None else {"error": r.error})
        rows.append(row)
        print(json.dumps(row, default=str), flush=True)
    return rows


def markdown(rows: list[dict], machine: str) -> str:
    lines = [f"Machine: {machine}.", "",
             "| pair | method | RE ° | TE % | SE % | before the fine stage (RE °) | trusted | route | support (agreeing pairs, "
             "coverage, depth agreement) | seconds |",
             "|---|---|---:|---:|---:|---:|---|---|---|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['pair']} | {r['method']} | — | — | — | | refused | | {r['error'][:90]} | |")
            continue
        sup = ""
        if "routes" in r:
            s = r["routes"][r["route"]]["support"]
            sup = f"{s.get('inlier_fraction', 0):.0%}, {s.get('coverage_fraction', 0):.0%}"
            if "depth_agreement" in s:
                sup += f", {s['depth_agreement']:.0%}"
        secs = r["seconds"]["total"] + r.get("lift_seconds", 0.0)
        before = f"{r['coarse']['RE_deg']:.3f}" if "coarse" in r else ""
        lines.append(f"| {r['pair']} | {r['method']} | {r['RE_deg']:.3f} | {r['TE_pct']:.3f} | {r['SE_pct']:.3f} | "
                     f"{before} | {r.get('trusted', '—')} | {r.get('route', '—')} | {sup} | {secs:.1f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pairs", nargs="+", type=Path, help="pair folders (or pair.json files)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--markdown", type=Path)
    ap.add_argument("--methods", nargs="+", default=(), help=f"a subset of {[*OURS, *FINE]} (default: all)")
    ap.add_argument("--no-open3d", action="store_true", help="leave out Open3D's classical pipeline")
    ap.add_argument("--device", default="cpu", help="registration's device (cpu, cuda)")
    ap.add_argument("--planned-views", action="store_true",
                    help="give the fine stage no training cameras (its poses are then planned around the overlap)")
    args = ap.parse_args()
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "?")
    machine = f"{cpu}, {torch.get_num_threads()} torch threads"
    if args.device != "cpu":
        machine += f", registration on {torch.cuda.get_device_name() if args.device.startswith('cuda') else args.device}"
    rows = [r for p in args.pairs
            for r in run_pair(p, tuple(args.methods), not args.no_open3d, args.device, not args.planned_views)]
    md = markdown(rows, machine)
    print(md)
    if args.json:
        write_text_atomic(args.json, json.dumps({"machine": machine, "rows": rows}, indent=1, default=str))
    if args.markdown:
        write_text_atomic(args.markdown, md + "\n")


if __name__ == "__main__":
    main()
