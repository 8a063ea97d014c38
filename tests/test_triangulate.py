"""Seed points triangulated from images with known poses (semantic-splatfacto's `triangulate_points`):
the kernels against slow references, points on the true surfaces of a ray-cast scene (lens distortion,
another image resolution, nerfstudio's pose normalisation), training images only, the on-disk cache,
the one-line error, and the fox capture when it is present."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from siren_ns.bench.raycast import RaycastSceneConfig, cameras, surface_distance, write_dataset
from siren_ns.bench.training import small_train_config
from siren_ns.method import triangulate as tri
from siren_ns.method.datamanager import SemanticSetupError

FOX = Path(os.environ.get("SIREN_FOX_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "fox"))
SCENE = RaycastSceneConfig(n_views=16, width=240, height=180, distortion=(0.15, -0.05, 0.002, 0.001))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The ray-cast scene at 240x180 in images/ and 120x90 in images_2/, OPENCV camera model."""
    return write_dataset(SCENE, tmp_path_factory.mktemp("raycast") / "data", downscales=(2,)).parent


# --- kernels against slow references -----------------------------------------------------------------


def _random_cameras(rng, n):
    c2w = []
    for _ in range(n):
        eye = rng.normal(size=3)
        eye = 4 * eye / np.linalg.norm(eye)
        c2w.append(_look_at(eye, rng.normal(scale=0.2, size=3)))
    return np.stack(c2w)


def _look_at(eye, target):
    from siren_ns.bench.raycast import look_at_c2w

    return look_at_c2w(np.asarray(eye, float), np.asarray(target, float))


def test_dlt_and_refinement_recover_exact_points_like_a_per_track_svd():
    rng = np.random.default_rng(0)
    c2w = _random_cameras(rng, 6)
    R, t = tri.world_to_camera(c2w)
    X = rng.uniform(-0.5, 0.5, (40, 3))
    track = np.repeat(np.arange(40), 3)
    image = np.concatenate([rng.choice(6, 3, replace=False) for _ in range(40)])
    Xc = np.einsum("oij,oj->oi", R[image], X[track]) + t[image]
    x = Xc[:, :2] / Xc[:, 2:]
    noisy = x + rng.normal(scale=1e-3, size=x.shape)
    H = tri.triangulate_dlt(track, noisy, R[image], t[image], 40)
    got = H[:, :3] / H[:, 3:]
    # the slow, obvious reference: one SVD per track of its stacked 2-row blocks
    for k in range(40):
        rows = []
        for o in np.flatnonzero(track == k):
            P = np.concatenate([R[image[o]], t[image[o]][:, None]], 1)
            rows += [noisy[o, 0] * P[2] - P[0], noisy[o, 1] * P[2] - P[1]]
        v = np.linalg.svd(np.array(rows))[2][-1]
        np.testing.assert_allclose(got[k], v[:3] / v[3], atol=1e-9)
    exact = tri.triangulate_dlt(track, x, R[image], t[image], 40)
    np.testing.assert_allclose(exact[:, :3] / exact[:, 3:], X, atol=1e-9)
    # Gauss-Newton lowers the reprojection error of the noisy DLT
    refined = tri.refine_points(got, track, noisy, R[image], t[image])
    before, _ = tri.reprojection_errors(got, track, noisy, R[image], t[image])
    after, _ = tri.reprojection_errors(refined, track, noisy, R[image], t[image])
    assert (after ** 2).sum() < (before ** 2).sum()


def test_undistortion_inverts_opencvs_distortion_model():
    """Our fixed-point inversion (OpenCV builds without undistortPointsIter exist) against OpenCV's forward model."""
    import cv2

    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 480.0, 240], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 0.001, -0.002, 0.01])
    x = rng.uniform(-0.6, 0.6, (500, 2))  # normalised coordinates, out to the corners of a wide lens
    uv, _ = cv2.projectPoints(np.c_[x, np.ones(len(x))], np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(tri.normalised_coordinates(uv.reshape(-1, 2), K, dist), x, atol=1e-9)
    np.testing.assert_allclose(tri.normalised_coordinates(uv.reshape(-1, 2), K, None),
                               (uv.reshape(-1, 2) - K[:2, 2]) / [500.0, 480.0])


def test_mutual_ratio_matches_equals_brute_force():
    rng = np.random.default_rng(1)
    a = rng.random((300, 128)).astype(np.float32)
    b = np.concatenate([a[:150] + 0.02 * rng.random((150, 128)).astype(np.float32),
                        rng.random((200, 128)).astype(np.float32)])
    got = {tuple(m) for m in tri.mutual_ratio_matches(a, b, 0.8).tolist()}
    an = a / np.linalg.norm(a, axis=1, keepdims=True)
    bn = b / np.linalg.norm(b, axis=1, keepdims=True)
    D = np.linalg.norm(an[:, None] - bn[None], axis=-1)
    want = set()
    for i in range(len(a)):
        j = int(D[i].argmin())
        r, c = np.sort(D[i]), np.sort(D[:, j])
        if D[:, j].argmin() == i and r[0] < 0.8 * r[1] and c[0] < 0.8 * c[1]:
            want.add((i, j))
    assert got == want and len(want) > 100


def test_tracks_and_ray_angles_against_loops():
    edges = np.array([[0, 1], [1, 2], [4, 5], [7, 5]])
    labels = tri.build_tracks(9, edges)
    assert labels[0] == labels[1] == labels[2] and labels[4] == labels[5] == labels[7]
    assert labels[0] != labels[4] and (labels[[3, 6, 8]] == -1).all() and set(labels[labels >= 0]) == {0, 1}
    rng = np.random.default_rng(2)
    X = rng.normal(size=(5, 3))
    track = rng.integers(0, 5, 30)
    centres = rng.normal(size=(30, 3)) * 3
    got = tri.max_ray_angles(X, track, centres, chunk=2)
    for k in range(5):
        d = centres[track == k] - X[k]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        want = np.degrees(np.arccos(np.clip(d @ d.T, -1, 1))).max() if len(d) > 1 else 0.0
        assert got[k] == pytest.approx(want, abs=1e-6)


def test_pose_neighbour_pairs_respect_the_view_angle():
    K, c2w = cameras(SCENE)
    pairs = tri.pose_neighbour_pairs(c2w, 3, 60.0)
    axes = c2w[:, :3, 2]
    cos = (axes[pairs[:, 0]] * axes[pairs[:, 1]]).sum(-1)
    assert len(pairs) >= len(c2w) and (cos >= np.cos(np.radians(60)) - 1e-12).all()
    assert (pairs[:, 0] < pairs[:, 1]).all()


# --- points on the true surfaces ----------------------------------------------------------------------


def _views(data: Path, folder: str = "images", distortion=SCENE.distortion) -> tri.Views:
    meta = json.loads((data / "transforms.json").read_text())
    K, _ = cameras(SCENE)
    c2w = np.stack([np.array(f["transform_matrix"]) @ np.diag([1.0, -1, -1, 1]) for f in meta["frames"]])
    files = [data / folder / Path(f["file_path"]).name for f in meta["frames"]]
    n = len(files)
    return tri.load_views(files, np.repeat(K[None], n, 0), [(SCENE.width, SCENE.height)] * n, c2w,
                          np.repeat(np.array([*distortion, 0.0])[None], n, 0), 0)


@pytest.fixture(scope="module")
def triangulated(dataset) -> tri.TriangulationResult:
    return tri.triangulate_views(_views(dataset), tri.TriangulationConfig())


def test_triangulated_points_lie_on_the_true_surfaces(triangulated):
    r = triangulated
    d = surface_distance(r.points, SCENE)
    print(f"{len(r.points)} points, {r.n_pairs} pairs, {r.seconds:.2f} s; distance to the surfaces: median "
          f"{np.median(d) * 1000:.1f} mm, 95 % {np.percentile(d, 95) * 1000:.1f} mm (pixel footprint ≈ 19 mm)")
    assert len(r.points) >= 500 and r.points.dtype == np.float64 and r.colors.dtype == np.uint8
    # the floor is 4 m across; a pixel at the scene's centre covers about 19 mm
    assert np.median(d) < 0.01 and np.percentile(d, 95) < 0.04 and (d < 0.1).mean() > 0.99
    assert (r.track_lengths >= 2).all()


def test_ignoring_the_lens_distortion_moves_points_off_the_surfaces(dataset, triangulated):
    """The distortion is strong enough to matter (about 6 px in the corners): the same images with it
    ignored triangulate further from the surfaces."""
    good = surface_distance(triangulated.points, SCENE)
    bad = surface_distance(tri.triangulate_views(_views(dataset, distortion=(0, 0, 0, 0)),
                                               tri.TriangulationConfig()).points, SCENE)
    assert np.median(bad) > 1.4 * np.median(good) and np.percentile(bad, 95) > 1.4 * np.percentile(good, 95)


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> Path:
    """One feature cache for the module (keyed by image content, so sharing it is safe)."""
    return tmp_path_factory.mktemp("features")


def _datamanager_config(data: Path, features: Path, points: Path, **triangulation):
    cfg = small_train_config(data, points.parent / "runs", steps=1, cache_dir=features)
    dm = cfg.pipeline.datamanager
    dm.points_cache_dir = points
    dm.triangulate_points = True
    dm.scene_box_from_points = True
    dm.dataparser.downscale_factor = 2  # train on images_2 ...
    dm.triangulation.image_folder = "images"  # ... triangulate from the full-resolution images
    for k, v in triangulation.items():
        setattr(dm.triangulation, k, v)
    return cfg


def test_datamanager_seeds_the_model_from_training_images_only(dataset, features, tmp_path):
    """In the dataparser's normalised frame (nerfstudio's defaults), from images at another resolution,
    with every eval image unreadable; the model starts from exactly those points, inside its scene box."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    cfg = _datamanager_config(data, features, tmp_path / "points")
    dp = cfg.pipeline.datamanager.dataparser
    dp.orientation_method, dp.center_method, dp.auto_scale_poses = "up", "poses", True
    dp.eval_mode, dp.eval_interval = "interval", 4
    meta = json.loads((data / "transforms.json").read_text())
    eval_names = [Path(f["file_path"]).name for i, f in enumerate(meta["frames"]) if i % 4 == 0]
    for name in eval_names:
        for folder in ("images", "images_2"):
            (data / folder / name).write_bytes(b"not an image")
    pipeline = cfg.pipeline.setup(device="cpu", test_mode="val")
    dm = pipeline.datamanager
    assert len(dm.train_dataset) == 12 and {Path(f).name for f in dm.eval_dataset.image_filenames} == set(eval_names)
    out = dm.train_dataparser_outputs
    pts = out.metadata["points3D_xyz"]
    assert pts.dtype == torch.float32 and out.metadata["points3D_rgb"].dtype == torch.uint8
    T, s = out.dataparser_transform.double(), out.dataparser_scale
    in_data = ((pts.double() / s - T[:, 3]) @ T[:, :3]).numpy()  # x_model = s (R x + t)  ->  x
    d = surface_distance(in_data, SCENE)
    assert len(pts) >= 300 and np.median(d) < 0.01 and np.percentile(d, 95) < 0.04
    model = pipeline.model
    assert model.num_points == len(pts) and torch.equal(model.means.detach().cpu(), pts)
    aabb = model.semantic_field.aabb.cpu()
    inside = ((pts >= aabb[0]) & (pts <= aabb[1])).all(1).float().mean()
    assert inside > 0.95 and torch.equal(aabb, dm.train_dataset.scene_box.aabb)


def test_second_setup_reads_the_points_from_the_cache(dataset, features, tmp_path, monkeypatch):
    cfg = _datamanager_config(dataset, features, tmp_path / "points")
    first = cfg.pipeline.datamanager.setup(device="cpu").train_dataparser_outputs.metadata
    assert len(list((tmp_path / "points").glob("*.npz"))) == 1

    def no_computing(*a, **k):
        raise AssertionError("triangulated again instead of reading the cache")

    monkeypatch.setattr(tri, "triangulate_views", no_computing)
    cfg = _datamanager_config(dataset, features, tmp_path / "points")
    again = cfg.pipeline.datamanager.setup(device="cpu").train_dataparser_outputs.metadata
    assert torch.equal(first["points3D_xyz"], again["points3D_xyz"])
    assert torch.equal(first["points3D_rgb"], again["points3D_rgb"])
    # other settings are another key
    cfg = _datamanager_config(dataset, features, tmp_path / "points", max_features=500)
    with pytest.raises(AssertionError, match="triangulated again"):
        cfg.pipeline.datamanager.setup(device="cpu")


def test_too_few_points_and_missing_images_are_one_line_errors(dataset, features, tmp_path):
    cfg = _datamanager_config(dataset, features, tmp_path / "points", min_points=10**7)
    with pytest.raises(SemanticSetupError, match=r"only \d+ points triangulated from the 12 training images"):
        cfg.pipeline.datamanager.setup(device="cpu")
    cfg = _datamanager_config(dataset, features, tmp_path / "points", image_folder="no_such_folder")
    with pytest.raises(SemanticSetupError, match=r"no_such_folder/frame_\d+\.png: cannot read the image"):
        cfg.pipeline.datamanager.setup(device="cpu")


def test_dataset_points_are_kept_when_the_dataparser_has_some(features, tmp_path):
    """triangulate_points only fills in: a dataset with SfM points keeps them."""
    from siren_ns.io.nerfstudio_dataset import write_point_cloud_ply

    data = tmp_path / "data"
    write_dataset(RaycastSceneConfig(n_views=4, width=64, height=48), data)
    write_point_cloud_ply(data / "sparse_pc.ply", torch.rand(50, 3), torch.rand(50, 3))
    meta = json.loads((data / "transforms.json").read_text())
    meta["ply_file_path"] = "sparse_pc.ply"
    (data / "transforms.json").write_text(json.dumps(meta))
    cfg = small_train_config(data, tmp_path / "runs", steps=1, cache_dir=features)
    cfg.pipeline.datamanager.triangulate_points = True
    cfg.pipeline.datamanager.triangulation.min_points = 10**7  # would fail if it triangulated
    dm = cfg.pipeline.datamanager.setup(device="cpu")
    assert dm.train_dataparser_outputs.metadata["points3D_xyz"].shape == (50, 3)


# --- the fox capture ----------------------------------------------------------------------------------


def _fox_views(frames, meta, folder="images_8"):
    n = len(frames)
    K = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1.0]])
    c2w = np.stack([np.array(f["transform_matrix"]) @ np.diag([1.0, -1, -1, 1]) for f in frames])
    dist = np.array([meta["k1"], meta["k2"], meta["p1"], meta["p2"], 0.0])
    files = [FOX / folder / Path(f["file_path"]).name for f in frames]
    return tri.load_views(files, np.repeat(K[None], n, 0), [(int(meta["w"]), int(meta["h"]))] * n, c2w,
                          np.repeat(dist[None], n, 0), 0)


def test_fox_halves_triangulate_consistently():
    """Each half of the capture from its own photos (images_8): enough points, and the two clouds,
    triangulated independently, lie on one surface: the nearest point of the other half is about as close as
    the nearest other point of the same half (the sampling spacing), and much closer than after moving one
    half by 1 % of the extent."""
    if not (FOX / "transforms.json").is_file():
        pytest.skip(f"fox capture not found at {FOX} (set SIREN_FOX_DATA)")
    meta = json.loads((FOX / "transforms.json").read_text())
    a = tri.triangulate_views(_fox_views(meta["frames"][:25], meta), tri.TriangulationConfig())
    b = tri.triangulate_views(_fox_views(meta["frames"][25:], meta), tri.TriangulationConfig())
    print(f"fox halves at images_8: {len(a.points)} and {len(b.points)} points ({a.seconds:.1f} s, {b.seconds:.1f} s)")
    assert len(a.points) > 800 and len(b.points) > 800
    A, B = torch.from_numpy(a.points), torch.from_numpy(b.points)
    lo, hi = np.percentile(a.points, [2, 98], axis=0)
    extent = float(np.linalg.norm(hi - lo))

    def q25(x, y, self_match=False):
        d = torch.cdist(x, y)
        if self_match:
            d.fill_diagonal_(float("inf"))
        return float(d.min(1).values.quantile(0.25)) / extent

    across, within = q25(B, A), q25(A, A, self_match=True)
    shifted = q25(B + torch.tensor([0.01 * extent, 0.0, 0.0], dtype=B.dtype), A)
    print(f"nearest-point distance, lower quartile, % of the extent: across halves {100 * across:.2f}, within one "
          f"half {100 * within:.2f}, across after a 1 % shift {100 * shifted:.2f}")
    assert across < 1.5 * within and across < 0.6 * shifted
