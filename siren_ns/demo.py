"""The demo: a generated Gaussian scene moved into another frame by a Sim(3), rendered before
and after with our renderer (the images must agree), and both maps written as .ply.

    python -m siren_ns.demo --output-dir demo_output
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import tyro
from rich.console import Console

from siren_ns.bench.synthetic import SceneConfig, make_scene
from siren_ns.geometry import Sim3
from siren_ns.images import psnr, save_png
from siren_ns.io.atomic import write_text_atomic
from siren_ns.io.ply import read_ply, write_ply
from siren_ns.render import PinholeCameras, orbit_cameras, render_map


@dataclass
class DemoConfig:
    output_dir: Path = Path("demo_output")
    """Where the renders, .ply files and transform.json are written."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    """The generated scene."""
    transform_seed: int = 7
    """Seed of the random Sim(3) that moves the scene into another frame."""
    n_views: int = 4
    """Number of views rendered around the scene."""
    width: int = 256
    """Render width in pixels."""
    height: int = 192
    """Render height in pixels."""


def main(cfg: DemoConfig) -> float:
    """Runs the demo; returns the PSNR between the before and after renders."""
    console = Console()
    out = cfg.output_dir
    t0 = time.perf_counter()
    with console.status("generating the scene"):
        scene = make_scene(cfg.scene)
    console.print(f"scene: {len(scene):,} Gaussians, SH degree {scene.sh_degree}, robust extent {scene.robust_extent():.2f} m")

    T_moved_scene = Sim3.random(torch.Generator().manual_seed(cfg.transform_seed), scale_range=(0.2, 5.0), max_translation=100.0)
    moved = scene.transformed(T_moved_scene)
    console.print(f"moved by a Sim(3): scale {T_moved_scene.s:.3f}, translation {T_moved_scene.t.norm():.1f} m")

    lo, hi = scene.robust_box()
    cams = orbit_cameras(((lo + hi) / 2).float(), 0.9 * (hi - lo).norm().item(), cfg.n_views, cfg.width, cfg.height,
                         fov_x_deg=60, elevation_deg=35)
    cams_moved = PinholeCameras(T_moved_scene.apply_to_poses(cams.c2w.double()).float(), cams.K, cams.width, cams.height)
    with console.status("rendering both maps"):
        before = render_map(scene, cams).rgb
        after = render_map(moved, cams_moved).rgb
    quality = psnr(after, before)
    max_diff = (after - before).abs().max().item()

    with console.status("writing outputs"):
        save_png(out / "before.png", torch.cat(list(before), dim=1))
        save_png(out / "after.png", torch.cat(list(after), dim=1))
        write_ply(scene, out / "scene.ply")
        write_ply(moved, out / "scene_moved.ply")
        write_text_atomic(out / "transform.json", json.dumps({"T_moved_scene": T_moved_scene.to_dict()}, indent=2))
        if not torch.equal(read_ply(out / "scene_moved.ply").sh_rest, moved.sh_rest):
            raise SystemExit(f"{out / 'scene_moved.ply'}: the written map does not read back exactly")

    console.print(f"renders of the map and of its moved copy (from moved cameras): PSNR {quality:.1f} dB, max |Δ| {max_diff:.4f}")
    console.print(f"wrote {out}/before.png, after.png, scene.ply, scene_moved.ply, transform.json in {time.perf_counter() - t0:.1f} s")
    return quality


def entrypoint() -> None:
    quality = main(tyro.cli(DemoConfig))
    if quality < 40.0:
        raise SystemExit(f"demo failed: before/after renders differ (PSNR {quality:.1f} dB < 40 dB)")


if __name__ == "__main__":
    entrypoint()
