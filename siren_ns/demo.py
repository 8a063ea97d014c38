"""The demo: two robots' maps of one generated scene, in unrelated frames, registered with no initial guess
and fused, offline; errors against the known ground truth printed, the fused run and a report written.

    python -m siren_ns.demo --output-dir demo_output
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro
from rich.console import Console

from siren_ns.bench.pairs import PairConfig, make_registration_pair
from siren_ns.bench.synthetic import SceneConfig
from siren_ns.cli.register import RegisterConfig, run
from siren_ns.geometry.metrics import rotation_error_deg, scale_error_pct, translation_error_pct
from siren_ns.geometry.sim3 import Sim3
from siren_ns.io.atomic import write_text_atomic
from siren_ns.io.ply import write_ply


def demo_pair() -> PairConfig:
    """A room with repeated objects, two crops overlapping by 40 %, floaters, jittered like trained maps."""
    return PairConfig(scene=SceneConfig(seed=11, n_gaussians=30_000, n_objects=10, n_repeated=3),
                      overlap=0.4, floaters=0.15, jitter=0.3, source_density=0.8, seed=11)


@dataclass
class DemoConfig:
    output_dir: Path = Path("demo_output")
    """Where the two input maps, the registration outputs and ground_truth.json are written."""
    pair: PairConfig = field(default_factory=demo_pair)
    """The generated scene and how the two robots' maps are cut from it."""
    register: RegisterConfig = field(default_factory=RegisterConfig)
    """ns-siren-register's settings (its inputs and output folder are set by the demo)."""


def main(cfg: DemoConfig) -> dict:
    """Runs the demo; returns RE (degrees), TE (%), SE (%) against the ground truth."""
    console = Console()
    out = cfg.output_dir
    t0 = time.perf_counter()
    with console.status("generating two robots' maps of one scene"):
        pair = make_registration_pair(cfg.pair)
        a, b = out / "inputs" / "robot_a.ply", out / "inputs" / "robot_b.ply"
        write_ply(pair.target, a)
        write_ply(pair.source, b)
    console.print(f"robot A: {len(pair.target):,} Gaussians, robot B: {len(pair.source):,} Gaussians; "
                  f"B's frame differs by scale {pair.T_target_source.s:.3f}, translation "
                  f"{pair.T_target_source.t.norm():.1f}, any rotation; {cfg.pair.overlap:.0%} overlap, "
                  f"{cfg.pair.scene.n_repeated} repeated objects, {cfg.pair.floaters:.0%} floaters")
    reg = dataclasses.replace(cfg.register, source=b, target=a, maps=(), output_dir=out / "fused")
    doc = run(reg, console)
    T = Sim3.from_dict(doc["T_target_source"])
    G = pair.T_target_source
    overlap_pts = pair.source.means[pair.source_in_overlap].double()
    errors = {
        "RE_deg": rotation_error_deg(T.R, G.R),
        "TE_pct": translation_error_pct(T, G, overlap_pts, pair.target.robust_extent()),
        "SE_pct": scale_error_pct(T, G),
    }
    write_text_atomic(out / "ground_truth.json", json.dumps(
        {"T_target_source": G.to_dict(), "errors": errors,
         "metrics": "RE: geodesic rotation error; TE: RMS error over B's overlap Gaussians / A's robust extent; "
                    "SE: |s_est/s - 1|"}, indent=2))
    console.print(f"against the ground truth: RE {errors['RE_deg']:.3f}°, TE {errors['TE_pct']:.3f} %, "
                  f"SE {errors['SE_pct']:.3f} %  (total {time.perf_counter() - t0:.0f} s)")
    console.print(f"report: {out / 'fused' / 'report.md'}")
    return errors


def entrypoint() -> None:
    errors = main(tyro.cli(DemoConfig))
    if not (errors["RE_deg"] < 1.0 and errors["TE_pct"] < 1.0):
        raise SystemExit(f"demo failed: RE {errors['RE_deg']:.3f}° / TE {errors['TE_pct']:.3f} % above 1° / 1 %")


if __name__ == "__main__":
    entrypoint()
