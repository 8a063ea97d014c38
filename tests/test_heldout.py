"""Held-out photo evaluation (siren_ns.bench.heldout): cameras, undistortion, frames, PSNR/SSIM."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from siren_ns.bench import fox_pairs as fp
from siren_ns.bench.heldout import HeldoutPhotos, _undistort, map_quality, read_heldout_photos, ssim
from siren_ns.bench.raycast import RaycastSceneConfig, write_dataset
from siren_ns.bench.synthetic import SceneConfig, make_scene
from siren_ns.geometry.sim3 import Sim3
from siren_ns.render import orbit_cameras, render_map
from siren_ns.render.cameras import OPENCV_TO_OPENGL


def test_heldout_frames_every_kth_and_bad_values():
    assert fp.heldout_frames(50, 10) == {5, 15, 25, 35, 45}
    assert fp.heldout_frames(50, 0) == set()
    with pytest.raises(fp.FoxPairError, match="holdout_every"):
        fp.heldout_frames(50, 1)


def test_photos_and_cameras_from_a_capture_folder(tmp_path):
    cfg = RaycastSceneConfig(n_views=4, width=160, height=120)
    capture = write_dataset(cfg, tmp_path / "capture", downscales=(2,)).parent
    meta = json.loads((capture / "transforms.json").read_text())
    names = [Path(meta["frames"][i]["file_path"]).name for i in (1, 3)]
    photos = read_heldout_photos(capture, names, "images_2")
    assert photos.images.shape == (2, 60, 80, 3) and (photos.cameras.width, photos.cameras.height) == (80, 60)
    assert photos.cameras.K[0, 0, 0].item() == pytest.approx(meta["fl_x"] / 2)
    assert photos.cameras.K[0, 0, 2].item() == pytest.approx(meta["cx"] / 2)
    c2w = torch.tensor(meta["frames"][3]["transform_matrix"], dtype=torch.float64) @ OPENCV_TO_OPENGL
    torch.testing.assert_close(photos.cameras.c2w[1].double(), c2w, atol=1e-6, rtol=0)
    with pytest.raises(FileNotFoundError, match="images_2/nope.png"):
        read_heldout_photos(capture, ["nope.png"], "images_2")


def test_undistortion_moves_a_dot_where_its_undistorted_ray_projects():
    """A dot drawn at a distorted pixel lands, after undistortion and cropping, at K_new · (its undistorted
    normalised coordinates): the crop's offset is in K_new."""
    w, h = 320, 240
    K = np.array([[250.0, 0, 161.0], [0, 250.0, 118.0], [0, 0, 1]])
    dist = np.array([0.08, -0.05, 0.001, -0.0005])
    img = np.zeros((h, w, 3), np.uint8)
    p = (250.0, 60.0)
    cv2.circle(img, (int(p[0]), int(p[1])), 3, (255, 255, 255), -1)
    und, K_new = _undistort(img, K, dist)
    assert und.shape[0] < h or und.shape[1] < w  # alpha 0 crops the border
    n = cv2.undistortPoints(np.array([[[int(p[0]), int(p[1])]]], np.float64), K, dist)[0, 0]
    q = K_new[:2, :2] @ n + K_new[:2, 2]
    g = und[..., 0].astype(np.float64)
    ys, xs = np.nonzero(g > 0.5 * g.max())
    centre = np.array([(xs * g[ys, xs]).sum(), (ys * g[ys, xs]).sum()]) / g[ys, xs].sum()
    assert np.abs(centre - q).max() < 1.0


def test_map_quality_carries_cameras_into_the_maps_frame():
    gmap = make_scene(SceneConfig(n_gaussians=3000, seed=2))
    lo, hi = gmap.robust_box()
    cams = orbit_cameras((lo + hi) / 2, 0.9 * (hi - lo).norm().item(), 3, 96, 72)
    with torch.no_grad():
        images = render_map(gmap, cams).rgb
    photos = HeldoutPhotos(["a.png", "b.png", "c.png"], images, cams)
    same = map_quality(gmap, photos, Sim3.identity())
    assert same["psnr"] > 60 and same["ssim"] > 0.999 and len(same["per_image"]) == 3
    T = Sim3(1.7, torch.linalg.matrix_exp(torch.tensor([[0, -0.4, 0.1], [0.4, 0, -0.2], [-0.1, 0.2, 0]],
                                                        dtype=torch.float64)), torch.tensor([3.0, -1.0, 2.0]))
    moved = gmap.transformed(T)
    assert map_quality(moved, photos, T)["psnr"] > 40  # the same images, seen in the moved frame
    assert map_quality(moved, photos, Sim3.identity())["psnr"] < same["psnr"] - 20


def test_ssim_bounds():
    a = torch.rand(40, 50, 3, generator=torch.Generator().manual_seed(0))
    assert ssim(a, a) == pytest.approx(1.0)
    assert ssim(a, torch.rand(40, 50, 3, generator=torch.Generator().manual_seed(1))) < 0.2


def test_floaters_are_visible_gaussians_away_from_every_submaps_confident_content():
    from siren_ns.bench.floaters import count_floaters, supported_cells
    from siren_ns.gaussians import GaussianMap

    def points_map(x, opacity):
        n = len(x)
        logit = torch.logit(torch.full((n, 1), opacity))
        return GaussianMap(means=x.float(), quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                           log_scales=torch.full((n, 3), -3.0), opacity_logits=logit, sh_dc=torch.zeros(n, 3),
                           sh_rest=torch.zeros(n, 0, 3))

    g = torch.Generator().manual_seed(0)
    a = torch.rand(500, 3, generator=g)  # submap A's content in [0, 1]^3
    b = torch.rand(500, 3, generator=g) + torch.tensor([5.0, 0, 0])  # submap B's, beside it
    supports = [supported_cells(a, 0.1), supported_cells(b, 0.1)]
    near = torch.tensor([[0.5, 0.5, 1.05], [5.5, 0.5, -0.05]])  # within a voxel of the content
    far = torch.tensor([[3.0, 0.5, 0.5], [0.5, 4.0, 0.5], [-2.0, -2.0, -2.0]])
    fused = points_map(torch.cat((a, b, near, far)), 0.9)
    assert count_floaters(fused, supports, 0.1) == 3
    assert count_floaters(fused, supports[:1], 0.1) == 3 + 500 + 1  # B's content is outside A's support
    faint = points_map(far, 0.01)
    assert count_floaters(faint, supports, 0.1) == 0  # below min_opacity: not visible
