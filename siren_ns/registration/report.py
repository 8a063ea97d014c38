"""report.md for a registration: what was matched, how well it is supported, and before/after pictures."""

from __future__ import annotations

from pathlib import Path

import torch

from siren_ns.gaussians import GaussianMap
from siren_ns.geometry.sim3 import Sim3
from siren_ns.images import save_png
from siren_ns.registration.contest import describe
from siren_ns.render import render_map
from siren_ns.render.view_planning import plan_views


def overlap_pictures(target: GaussianMap, source: GaussianMap, T_target_source: Sim3, folder: Path, name: str,
                     width: int = 320, height: int = 240, n_views: int = 2, T_coarse: Sim3 | None = None) -> list[str]:
    """Renders around the region where the registered source lands on the target: the target alone, both maps
    before registration (source taken as if in the target's frame), after the coarse stage when `T_coarse` is
    given (the fine stage refined it), and after. -> PNG file names written"""
    moved = source.transformed(T_target_source)
    lo_t, hi_t = target.robust_box()
    m = moved.means
    near = ((m >= lo_t) & (m <= hi_t)).all(-1)  # the moved source inside the target's box: the overlap
    region = moved.select(near) if near.sum() >= 100 else target
    cams = plan_views(region, n_views, 0, width, height, distance=0.8)
    as_is = GaussianMap.concat([target.without_features(), source.without_features()])
    fused = GaussianMap.concat([target.without_features(), moved.without_features()])
    stages = [("target", target), ("before", as_is)]
    if T_coarse is not None:
        stages.append(("coarse", GaussianMap.concat([target.without_features(),
                                                     source.transformed(T_coarse).without_features()])))
    files = []
    for label, gmap in stages + [("after", fused)]:
        with torch.no_grad():
            rgb = render_map(gmap, cams).rgb
        fname = f"{name}_{label}.png"
        save_png(folder / fname, torch.cat(list(rgb), dim=1))
        files.append(fname)
    return files


def report_markdown(title: str, pairs: list[dict], fused_info: dict) -> str:
    """Markdown text of the report; pictures are referenced by the file names in each pair's "pictures"."""
    lines = [f"# {title}", ""]
    for p in pairs:
        lines += [f"## {Path(p['source']).name} → {Path(p['target']).name}", ""]
        lines.append(f"- trusted: **{p['trusted']}** ({p['reason']})")
        lines.append(f"- selection: {p['rule']}")
        T = p["T_target_source"]
        lines.append(f"- scale {T['scale']:.6g}, translation {['%.4g' % v for v in T['translation']]}")
        c, s = p["counts"], p["support"]
        sel = c.get("selected")  # the pooled (union) route selects nothing of its own
        lines.append(f"- Gaussians: source {c['gaussians']['source']:,}, target {c['gaussians']['target']:,}; "
                     + (f"selected {sel['source']:,} / {sel['target']:,}; " if sel else "")
                     + f"pairs {c['matched_pairs']:,}; inliers {c['inlier_pairs']:,} "
                     f"({s['inlier_fraction']:.1%}, covering {s['coverage_voxels']} voxels, "
                     f"{s['coverage_fraction']:.0%} of those matched)")
        if s.get("depth_pixels"):
            lines.append(f"- depth agreement: {s['depth_agreement']:.0%} of the {s['depth_pixels']:,} pixels both maps "
                         f"draw in {s['depth_views']} views of the overlap")
        lines.append(f"- route: **{p.get('route', 'semantic')}**")
        for name, r in p.get("routes", {}).items():
            rs = r["support"]
            fig = (f"{rs['inlier_fraction']:.1%} of {r['counts'].get('matched_pairs', 0):,} pairs agree, coverage "
                   f"{rs['coverage_fraction']:.0%}" if "inlier_fraction" in rs else "no transform")
            if rs.get("depth_pixels"):
                fig += f", depth agreement {rs['depth_agreement']:.0%}"
            lines.append(f"  - {name}: {'trusted' if r['trusted'] else 'not trusted'}; {fig}; {r['reason']}")
        if s.get("contest"):
            lines.append(f"- {describe(s['contest'])}")
        f = p.get("fine")
        if f:
            lines.append(f"- fine stage: **{'refined' if f['refined'] else 'coarse transform kept'}**, "
                         f"{'confirmed' if f['confirmed'] else 'not confirmed'} by the renders "
                         f"({f['render_agreement']:.0%} of the overlap's pixels agree; coarse stage: "
                         f"{'trusted' if f['coarse_trusted'] else 'not trusted'}); {f['reason']}")
            lines.append(f"  - poses: {f['views'].get('planned', 0)} planned, {f['views'].get('kept', 0)} kept "
                         f"(too little drawn {f['views'].get('too_little_drawn', 0)}, dissimilar "
                         f"{f['views'].get('dissimilar', 0)})")
        errors = p.get("errors") or {}
        if "error" in errors:
            lines.append(f"- ground truth not compared: {errors['error']}")
            errors = {}
        for stage, e in errors.items():
            lines.append(f"- error after the {stage} stage (ground truth given): RE {e['RE_deg']:.4f}°, "
                         f"TE {e['TE_pct']:.4f} %, SE {e['SE_pct']:.4f} %")
        lines.append("- seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in p["seconds"].items()))
        labels = [Path(x).stem.rsplit("_", 1)[-1] for x in p["pictures"]]
        lines += ["", "| " + " | ".join(labels) + " |", "|" + "---|" * len(labels),
                  "| " + " | ".join(f"![{x}]({x})" for x in p["pictures"]) + " |", ""]
    lines += ["## Fused map", "", f"- {fused_info['gaussians']:,} Gaussians", f"- nerfstudio run: `{fused_info['config']}`",
              f"- .ply: `{fused_info['ply']}`"]
    cov = fused_info.get("coverage") or {}
    if cov.get("applied"):
        lines.append("- overlap kept from the map whose training cameras saw it in more views; dropped: "
                     + ", ".join(f"{n:,} from `{p}`" for p, n in cov["dropped"].items()))
    if fused_info.get("duplicates_dropped"):
        lines.append(f"- {fused_info['duplicates_dropped']:,} Gaussians dropped as duplicates (dedupe radius)")
    lines.append("")
    return "\n".join(lines)
