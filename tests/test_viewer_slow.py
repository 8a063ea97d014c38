"""ns-viewer as a user sees it: a finetuned run opened in ns-viewer on loopback and in headless Chromium.
Slow (about a minute and a half on 2 cores); needs Debian's `chromium` package (skipped without it)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.bench.viewer_check import check_viewer, find_chromium
from siren_ns.cli.finetune import FinetuneConfig, run
from siren_ns.cli.register import RegisterConfig
from siren_ns.cli.register import run as register
from siren_ns.finetune.views import ViewPlanConfig
from siren_ns.geometry.sim3 import Sim3
from siren_ns.io import write_ply
from siren_ns.registration.pipeline import CoarseConfig

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(find_chromium() is None, reason="no Chromium (Debian: apt-get install chromium)")]


def test_finetuned_run_shows_a_rendered_frame_in_the_browser(tmp_path):
    cfg = SUITES["easy"](0)
    pair = make_registration_pair(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, n_gaussians=4000)))
    # ns-viewer opens at viser's default camera, near the origin looking at it (as for nerfstudio's own runs,
    # whose poses it normalises): put the scene there, about one unit across
    lo, hi = pair.target.robust_box()
    size = (hi - lo).norm().item()
    to_view = Sim3(1 / size, torch.eye(3, dtype=torch.float64), -(lo + hi).double() / 2 / size)
    write_ply(pair.target.transformed(to_view), tmp_path / "a.ply")
    write_ply(pair.source.transformed(to_view), tmp_path / "b.ply")
    doc = register(RegisterConfig(source=tmp_path / "b.ply", target=tmp_path / "a.ply", output_dir=tmp_path / "reg",
                                  fine=False, coarse=CoarseConfig(route="semantic"), dataset_views=2, view_width=64,
                                  view_height=48))
    ft = run(FinetuneConfig(load_config=Path(doc["fused"]["config"]), output_dir=tmp_path / "ft", iterations=10,
                            views=ViewPlanConfig(orbit=4, random=4, width=64, height=48), device="cpu"))
    r = check_viewer(ft.config, timeout=240, settle=5, viewer_log=tmp_path / "ns-viewer.log")
    log = (tmp_path / "ns-viewer.log").read_text()[-2000:]
    assert r.server_frames >= 1, f"the viewer never sent a rendered frame within 240 s; its log ends:\n{log}"
    assert r.frame_drawn > 0.2, f"the viewer's first frame is blank or only background ({r.frame_drawn:.0%} drawn)"
    assert r.screenshot is not None
    assert r.screenshot_drawn > 0.1, (
        f"the viewer sent {r.server_frames} frames ({r.frame_drawn:.0%} drawn), but the browser drew "
        f"{r.screenshot_drawn:.0%} of its render area: the browser could not draw them (no WebGL?)")
