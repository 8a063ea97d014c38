#!/usr/bin/env python
"""Feature-lifting benchmark (issue 8, item 2): which lifting gives plain maps features that register.

For each pair, both maps lose their features (`GaussianMap.without_features`) and get them lifted again by
each variant; the pair is then registered with `register_pair` (the default CoarseConfig on the semantic route:
the route lifting feeds) and scored against the ground truth.

    .venv/bin/python scripts/bench_lift.py --suites easy hard cropped --seeds 2 --json bench_out/lift.json
    .venv/bin/python scripts/bench_lift.py --fox bench_out/fox_pairs --variants weights-box weights-content

Variants (`VARIANTS`): "centre-unoriented" is the lifting before issue 8 (the mean of the 2D features sampled
at each Gaussian's centre over the views that see it, depth test, 20 views of 256 x 192), kept here only as the
baseline; "centre" is the same in the skew-oriented frame (`plan_views(..., oriented=True)`); the others are
`siren_ns.registration.lift` with the LiftConfig shown.

Pairs: the easy and hard suites of `siren_ns.bench.pairs`; "cropped", the easy suite with the target cut down to
the shared band (its extent about half the source's: box-planned views then see the two maps at different pixel
scales); `--fox DIR`, real pairs (the `pair.json` files under DIR, see `fox_pairs`): their baked features as
trained, then both maps lifted.

Reported per row: inlier_fraction and coverage_fraction (the support figures of the trust decision), trusted,
RE (degrees), TE (% of the target's robust extent), SE (%), seconds per lifted map, and `top1`, a diagnostic
that needs no RANSAC: of 2000 opaque source Gaussians in the overlap, the fraction whose most similar target
Gaussian (centred cosine, as matching uses) lies within 2 % of the target's extent of the true position.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time
from pathlib import Path

import torch

from siren_ns.bench.pairs import SUITES, RegistrationPair, make_registration_pair
from siren_ns.gaussians import GaussianMap
from siren_ns.geometry import metrics
from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.lift import LiftConfig, lift_features
from siren_ns.registration.pipeline import CoarseConfig, register_pair
from siren_ns.registration.similarity import normalise_features
from siren_ns.render import render_map
from siren_ns.render.view_planning import plan_views
from siren_ns.semantics import get_encoder, sample_features

VARIANTS: dict[str, LiftConfig | None] = {
    "centre-unoriented": None,
    "centre": None,
    "default": LiftConfig(),
}
_BASE = dict(planning="box", rotations=1, image_scales=(1.0,), oriented=True, weights_resolution=1.0)
for _name, _kw in {
    "weights-box": {},
    "weights-content": dict(planning="content"),
    "weights-box-ms3": dict(image_scales=(0.5, 1.0, 2.0)),
    "weights-box-rot2": dict(rotations=2),
    "weights-box-rot4": dict(rotations=4),
    "weights-box-rot8": dict(rotations=8),
    "weights-box-rot4-unoriented": dict(rotations=4, oriented=False),
    "weights-box-rot4-ms2": dict(rotations=4, image_scales=(0.5, 1.0)),
    "weights-box-rot4-ms3": dict(rotations=4, image_scales=(0.5, 1.0, 2.0)),
    "weights-content-rot4": dict(planning="content", rotations=4),
    "weights-content-rot4-ms3": dict(planning="content", rotations=4, image_scales=(0.5, 1.0, 2.0)),
    "weights-box-half": dict(weights_resolution=0.5),
    "weights-box-rot4-half": dict(rotations=4, weights_resolution=0.5),
    "weights-content-rot4-half": dict(planning="content", rotations=4, weights_resolution=0.5),
}.items():
    VARIANTS[_name] = LiftConfig(**dict(_BASE, **_kw))


# ---------------------------------------------------------------------------------------------
# The lifting before issue 8, as the baseline


def lift_at_centres(gmap: GaussianMap, views: int = 16, inside: int = 4, width: int = 256, height: int = 192,
                    tol: float = 0.03, encoder: str = "xfeat", oriented: bool = False) -> GaussianMap:
    """Mean of the 2D features at each Gaussian's centre over the views whose depth agrees (old lifting;
    oriented=False is exactly the old view planning)."""
    enc = get_encoder(encoder)
    cams = plan_views(gmap, views, inside, width, height, oriented=oriented)
    means = gmap.means.float()
    dev = gmap.device
    total = torch.zeros(len(gmap), enc.dim, device=dev)
    count = torch.zeros(len(gmap), device=dev)
    for i in range(len(cams)):
        cam = cams[i].to(dev)
        with torch.no_grad():
            out = render_map(gmap, cam)
            fmap = enc.encode(out.rgb.clamp(0, 1))[0]
        w2c = cam.viewmats[0]
        x = means @ w2c[:3, :3].T + w2c[:3, 3]
        z = x[:, 2]
        uv = x[:, :2] / z.clamp_min(1e-9)[:, None] @ cam.K[0, :2, :2].T + cam.K[0, :2, 2]
        inside_img = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        idx = torch.nonzero(inside_img).squeeze(-1)
        px = uv[idx].long()
        d = out.depth[0, ..., 0][px[:, 1], px[:, 0]]
        a = out.alpha[0, ..., 0][px[:, 1], px[:, 0]]
        seen = (a > 0.5) & ((z[idx] - d).abs() <= tol * d)
        idx = idx[seen]
        if len(idx):
            total[idx] += sample_features(fmap, uv[idx], (width, height))
            count[idx] += 1
    seen = count > 0
    feats = total / count.clamp_min(1)[:, None]
    if not seen.all():
        from scipy.spatial import cKDTree

        _, j = cKDTree(means[seen].double().cpu().numpy()).query(means[~seen].double().cpu().numpy(), k=1)
        feats[~seen] = feats[seen][torch.from_numpy(j).to(dev)]
    feats = torch.nn.functional.normalize(feats, dim=-1)
    return dataclasses.replace(gmap, features=feats.half(), encoder=enc.name,
                               extra=dict(gmap.extra, lifted={"views": len(cams), "seen_fraction": float(seen.float().mean())}))


# ---------------------------------------------------------------------------------------------
# Pairs


def cropped_pair(seed: int) -> RegistrationPair:
    """The easy pair with the target cut down to the Gaussians within 3 % of its extent of the source's overlap
    band (mapped by the true transform): the target's extent shrinks to about half the source's."""
    from scipy.spatial import cKDTree

    pair = make_registration_pair(SUITES["easy"](seed))
    band = pair.T_target_source.apply(pair.source.means[pair.source_in_overlap].double())
    d, _ = cKDTree(band.numpy()).query(pair.target.means.double().numpy(), k=1)
    keep = torch.from_numpy(d) < 0.03 * pair.target.robust_extent()
    return dataclasses.replace(pair, target=pair.target.select(keep))


def make_pair(suite: str, seed: int) -> RegistrationPair:
    return cropped_pair(seed) if suite == "cropped" else make_registration_pair(SUITES[suite](seed))


def fox_pairs(root: Path) -> list[tuple[str, GaussianMap, GaussianMap, Sim3 | None]]:
    """Real pairs: every `pair.json` under `root` (as the fox-pair builder writes them: "source"/"target" with
    the run's "config", and "T_target_source_data_frames" {"scale", "rotation", "translation"}), the truth moved
    into the runs' model frames through their dataparser transforms."""
    from siren_ns.io import read_map
    from siren_ns.geometry.frames import model_from_data

    out = []
    for spec in sorted(root.rglob("pair.json")):
        meta = json.loads(spec.read_text())
        src, tgt = read_map(meta["source"]["config"]), read_map(meta["target"]["config"])
        T = None
        if "T_target_source_data_frames" in meta:
            t = meta["T_target_source_data_frames"]
            T = Sim3(float(t["scale"]), torch.tensor(t["rotation"], dtype=torch.float64),
                     torch.tensor(t["translation"], dtype=torch.float64))
            dps, dpt = src.extra.get("dataparser_transforms"), tgt.extra.get("dataparser_transforms")
            if dps is not None and dpt is not None:
                T = model_from_data(dpt) @ T @ model_from_data(dps).inverse()
        out.append((spec.parent.name, src, tgt, T))
    return out


# ---------------------------------------------------------------------------------------------
# Scoring


def top1(source: GaussianMap, target: GaussianMap, T: Sim3, overlap: torch.Tensor | None, n: int = 2000) -> float:
    """Fraction of opaque source Gaussians (in the overlap) whose best centred-cosine target match lies within
    2 % of the target's extent of where T puts them."""
    g = torch.Generator().manual_seed(0)
    ok_s = source.opacities >= 0.3
    if overlap is not None:
        ok_s &= overlap
    ok_t = target.opacities >= 0.3
    xs = T.apply(source.means[ok_s].double())
    xt = target.means[ok_t].double()
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xt.numpy()).query(xs.numpy(), k=1)
    r = 0.02 * target.robust_extent()
    cand = torch.nonzero(torch.from_numpy(d) < r).squeeze(-1)  # source points that have a true partner
    if len(cand) == 0:
        return float("nan")
    pick = cand[torch.randperm(len(cand), generator=g)[:n]]
    fs, ft = normalise_features(source.features[ok_s], target.features[ok_t])
    best = (fs[pick] @ ft.T).argmax(-1)
    return float(((xt[best] - xs[pick]).norm(dim=-1) < r).float().mean())


def register_and_score(source, target, T_true, overlap) -> dict:
    cfg = CoarseConfig()
    if any(f.name == "route" for f in dataclasses.fields(CoarseConfig)):
        cfg = dataclasses.replace(cfg, route="semantic")
    row: dict = {}
    if T_true is not None:
        row["top1"] = top1(source, target, T_true, overlap)
    t = time.perf_counter()
    try:
        res = register_pair(source, target, cfg)
    except Exception as e:  # noqa: BLE001 - a refusal (or a crash) is a row, not the end of the benchmark
        row.update(error=f"{type(e).__name__}: {e}", register_s=time.perf_counter() - t)
        return row
    row.update(trusted=res.trusted, reason=res.reason, register_s=time.perf_counter() - t,
               inlier_fraction=res.support.get("inlier_fraction"), coverage_fraction=res.support.get("coverage_fraction"))
    if T_true is not None:
        pts = source.means[overlap].double() if overlap is not None else source.means.double()
        T = res.T_target_source
        row.update(re_deg=metrics.rotation_error_deg(T.R, T_true.R),
                   te_pct=metrics.translation_error_pct(T, T_true, pts, target.robust_extent()),
                   se_pct=metrics.scale_error_pct(T, T_true))
    return row


def lift(gmap: GaussianMap, variant: str, overrides: dict, device: str) -> tuple[GaussianMap, float]:
    plain = gmap.without_features()
    t = time.perf_counter()
    cfg = VARIANTS[variant]
    if cfg is None:
        out = lift_at_centres(plain.to(device), oriented=variant == "centre").to("cpu")
    else:
        out = lift_features(plain, dataclasses.replace(cfg, **overrides), device=device)
    if device == "cuda":
        torch.cuda.synchronize()
    return out, time.perf_counter() - t


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, v = it.split("=", 1)
        default = getattr(LiftConfig(), k)
        if isinstance(default, tuple):
            out[k] = tuple(float(x) for x in v.split(","))
        elif isinstance(default, bool):
            out[k] = v.lower() in ("1", "true", "yes")
        else:
            out[k] = type(default)(v)
    return out


def fmt(v, spec=".3f"):
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def markdown(rows: list[dict]) -> str:
    lines = ["| pair | variant | top1 | inlier_fraction | coverage_fraction | trusted | RE ° | TE % | SE % | s/map |",
             "|---|---|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['pair']} | {r['variant']} | {fmt(r.get('top1'))} | {fmt(r.get('inlier_fraction'))} | "
                     f"{fmt(r.get('coverage_fraction'))} | {r.get('trusted', r.get('error', '')[:40])} | "
                     f"{fmt(r.get('re_deg'), '.2f')} | {fmt(r.get('te_pct'), '.2f')} | {fmt(r.get('se_pct'), '.2f')} | "
                     f"{fmt(r.get('lift_s_per_map'), '.1f')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", nargs="*", default=["easy", "hard", "cropped"], choices=["easy", "hard", "cropped"])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="LiftConfig overrides for every weight variant (e.g. outside_views=8 scales=0.5,1)")
    ap.add_argument("--fox", type=Path, default=None, help="folder of real pairs (see fox_pairs)")
    ap.add_argument("--device", default="cpu", help="where lifting renders (cpu, cuda); registration runs on the CPU")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--markdown", type=Path, default=None)
    args = ap.parse_args(argv)
    overrides = parse_overrides(args.set)

    pairs = []
    for suite in args.suites:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            pairs.append((f"{suite}-{seed}", lambda suite=suite, seed=seed: make_pair(suite, seed)))
    rows = []
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads", flush=True)

    def run(name, source, target, T, overlap):
        for variant in args.variants:
            s, ts = lift(source, variant, overrides, args.device)
            t, tt = lift(target, variant, overrides, args.device)
            row = {"pair": name, "variant": variant, "lift_s_per_map": (ts + tt) / 2, "lift_s": [ts, tt],
                   "lifted": [s.extra.get("lifted"), t.extra.get("lifted")], "overrides": overrides}
            row.update(register_and_score(s, t, T, overlap))
            rows.append(row)
            print(markdown([row]).splitlines()[-1], flush=True)
            if args.json:
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(json.dumps(rows, indent=1, default=str))

    for name, make in pairs:
        pair = make()
        run(name, pair.source, pair.target, pair.T_target_source, pair.source_in_overlap)
    if args.fox is not None:
        for name, src, tgt, T in fox_pairs(args.fox):
            if src.features is not None and tgt.features is not None:
                row = {"pair": f"fox-{name}", "variant": "baked features"}
                row.update(register_and_score(src, tgt, T, None))
                rows.append(row)
                print(markdown([row]).splitlines()[-1], flush=True)
            run(f"fox-{name}", src, tgt, T, None)
    text = markdown(rows)
    print(text)
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
