"""The structure-from-motion route of the fine stage on synthetic keypoints: a known Sim(3) between the frames of
two groups of cameras is recovered through pycolmap, and failures come back as T None with a reason."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from siren_ns.geometry.sim3 import Sim3
from siren_ns.registration.sfm_align import SfmConfig, SfmResult, sfm_align, umeyama
from siren_ns.render.cameras import intrinsics, ring_cameras

pycolmap = pytest.importorskip("pycolmap")

W, H = 320, 240


def rotation_about(axis, degrees: float) -> torch.Tensor:
    a = torch.nn.functional.normalize(torch.tensor(axis, dtype=torch.float64), dim=0)
    S = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    th = math.radians(degrees)
    return torch.eye(3, dtype=torch.float64) + math.sin(th) * S + (1 - math.cos(th)) * S @ S


T_1_0 = Sim3(1.7, rotation_about([0.3, -0.5, 0.8], 20.0), torch.tensor([0.4, -1.2, 2.0]))
"""The known transform from group 0's frame (the world of the synthetic scene) into group 1's."""


def synthetic(n_points: int = 400, n_per_group: int = 8, noise_px: float = 0.3, outlier_frac: float = 0.1,
              same_poses: bool = False, seed: int = 0) -> dict:
    """Points in a flattened box seen by two rings of cameras; group 1's poses are given in T_1_0's frame.

    same_poses: group 1 sits where group 0 does (the fine stage renders both maps at the same poses); otherwise it
    is a second ring at other elevations and radius. Keypoints: projections plus noise, in random order, plus 50
    unmatched distractors per image; matches: every pair seeing ≥ 20 common points, plus `outlier_frac` random pairs.
    """
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (n_points, 3)) * np.array([1.0, 1.0, 0.6])
    K = intrinsics(60.0, W, H, dtype=torch.float64).numpy()
    centre = torch.zeros(3, dtype=torch.float64)
    c2w_0 = ring_cameras(centre, 3.5, n_per_group, W, H, seed=seed).c2w.double().numpy()
    c2w_1 = c2w_0.copy() if same_poses else ring_cameras(
        centre, 3.0, n_per_group, W, H, elevations_deg=(30.0, 50.0), seed=seed + 1).c2w.double().numpy()
    world = np.concatenate([c2w_0, c2w_1])
    group = np.repeat([0, 1], n_per_group)
    c2w = world.copy()
    c2w[group == 1] = T_1_0.apply_to_poses(torch.from_numpy(world[group == 1])).numpy()

    keypoints, index_of_point = [], []
    for pose in world:
        w2c = np.linalg.inv(pose)
        Xc = X @ w2c[:3, :3].T + w2c[:3, 3]
        uvw = Xc @ K.T
        uv = uvw[:, :2] / uvw[:, 2:]
        seen = np.nonzero((Xc[:, 2] > 0.1) & (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H))[0]
        seen = rng.permutation(seen)
        distractors = rng.uniform((0, 0), (W, H), (50, 2))
        kp = np.concatenate([uv[seen] + rng.normal(0.0, noise_px, (len(seen), 2)), distractors])
        lookup = np.full(n_points, -1)
        lookup[seen] = np.arange(len(seen))
        keypoints.append(kp.astype(np.float32))
        index_of_point.append(lookup)
    matches = {}
    V = len(world)
    for i in range(V):
        for j in range(i + 1, V):
            common = np.nonzero((index_of_point[i] >= 0) & (index_of_point[j] >= 0))[0]
            if len(common) < 20:
                continue
            good = np.stack([index_of_point[i][common], index_of_point[j][common]], 1)
            n_bad = int(outlier_frac * len(good))
            bad = np.stack([rng.integers(0, len(keypoints[i]), n_bad), rng.integers(0, len(keypoints[j]), n_bad)], 1)
            matches[(i, j)] = rng.permutation(np.concatenate([good, bad]))
    return dict(keypoints=keypoints, matches=matches, group=group, c2w=c2w, K=K, width=W, height=H)


def errors(T: Sim3, truth: Sim3, points: torch.Tensor) -> tuple[float, float, float]:
    """(rotation error in degrees, relative scale error, largest error on `points` relative to their extent)."""
    cos = ((torch.trace(T.R @ truth.R.T) - 1) / 2).clamp(-1, 1)
    extent = (truth.apply(points)[:, None] - truth.apply(points)[None]).norm(dim=-1).max()
    return (math.degrees(torch.arccos(cos).item()), abs(T.s / truth.s - 1),
            ((T.apply(points) - truth.apply(points)).norm(dim=-1).max() / extent).item())


@pytest.mark.parametrize("same_poses", [False, True], ids=["two-rings", "same-poses"])
def test_recovers_known_sim3(same_poses, tmp_path):
    data = synthetic(same_poses=same_poses)
    res = sfm_align(**data, cfg=SfmConfig(), workdir=tmp_path)
    assert isinstance(res, SfmResult)
    assert res.reason == "ok" and res.T_0_1 is not None
    assert res.registered == (8, 8)
    assert res.points >= 350  # 400 points, all seen by several cameras
    assert res.reprojection_error < 1.0
    truth = T_1_0.inverse()
    rot, scale, move = errors(res.T_0_1, truth, torch.from_numpy(data["c2w"][data["group"] == 1, :3, 3]))
    # 0.3 px noise over a 60° field of 320 px: the fits land around 0.02°, 1e-4 in scale and 1e-3 in position.
    assert rot < 0.2 and scale < 0.01 and move < 0.01, (rot, scale, move)
    extent = np.ptp(data["c2w"][data["group"] == 0, :3, 3], axis=0).max()
    assert res.centre_residual < 0.01 * extent
    # The database and model stay in the given workdir, with the intrinsics held fixed.
    assert (tmp_path / "database.db").exists()
    rec = pycolmap.Reconstruction(str(next((tmp_path / "sparse").iterdir())))
    K = data["K"]
    (cam,) = rec.cameras.values()
    assert cam.model_name == "PINHOLE"
    np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=0, atol=1e-9)


def test_too_few_matches_gives_reason():
    data = synthetic()
    data["matches"] = {ij: m[:5] for ij, m in data["matches"].items()}
    res = sfm_align(**data, cfg=SfmConfig())
    assert res.T_0_1 is None and "too few matches" in res.reason
    assert res.registered == (0, 0) and math.isnan(res.centre_residual)


def test_no_cross_group_pairs_gives_reason():
    data = synthetic()
    group = data["group"]
    data["matches"] = {(i, j): m for (i, j), m in data["matches"].items() if group[i] == group[j]}
    res = sfm_align(**data, cfg=SfmConfig())
    assert res.T_0_1 is None and "cross-group" in res.reason


@pytest.mark.parametrize("calibrated_pairs_only", [True, False], ids=["calibrated-pairs", "shared-points"])
def test_group_without_registered_images_gives_none(calibrated_pairs_only):
    """Cross-group matches that are all wrong: group 1 cannot join group 0's model (it may make its own).

    Random matches often fit a fundamental matrix; by default those pairs are dropped. Let them through, and the
    mapper glues the two groups into one model by a few wrong points, which the shared-point guards must catch
    (fewer RANSAC trials there only save time).
    """
    cfg = SfmConfig(calibrated_pairs_only=calibrated_pairs_only, verify_max_trials=300)
    reason = "too few images registered" if calibrated_pairs_only else "too few 3D points seen by both groups"
    data = synthetic()
    group = data["group"]
    rng = np.random.default_rng(1)
    for (i, j), m in data["matches"].items():
        if group[i] != group[j]:
            n = len(m)
            data["matches"][(i, j)] = np.stack([rng.permutation(len(data["keypoints"][i]))[:n],
                                                rng.permutation(len(data["keypoints"][j]))[:n]], 1)
    res = sfm_align(**data, cfg=cfg)
    assert res.T_0_1 is None
    assert reason in res.reason, res.reason
    if calibrated_pairs_only:
        assert min(res.registered) == 0


def test_wrong_known_poses_give_none():
    """Known centres of group 1 that no similarity maps the reconstruction onto: a reason, not a transform."""
    data = synthetic(n_per_group=6)
    c2w = data["c2w"].copy()
    ones = np.nonzero(data["group"] == 1)[0]
    c2w[ones[:2], :3, 3] = c2w[ones[:2][::-1], :3, 3]  # two images' centres swapped
    res = sfm_align(**{**data, "c2w": c2w}, cfg=SfmConfig())
    assert res.T_0_1 is None and "disagrees with the known poses" in res.reason, res.reason
    assert res.centre_residual > 0.05


def test_too_few_points_gives_none():
    res = sfm_align(**synthetic(n_per_group=6), cfg=SfmConfig(min_points=10**6))
    assert res.T_0_1 is None and "too few 3D points" in res.reason
    assert res.registered == (6, 6) and res.points > 0


def test_bad_inputs_raise():
    data = synthetic(n_points=100, n_per_group=3)
    with pytest.raises(ValueError, match="group"):
        sfm_align(**{**data, "group": data["group"][:-1]}, cfg=SfmConfig())
    with pytest.raises(ValueError, match="out of range"):
        (i, j), m = next(iter(data["matches"].items()))
        sfm_align(**{**data, "matches": {(i, j): m + 10**6}}, cfg=SfmConfig())


def test_umeyama_exact():
    g = torch.Generator().manual_seed(3)
    T = Sim3.random(g)
    p = torch.randn(10, 3, generator=g, dtype=torch.float64)
    est, res = umeyama(p.numpy(), T.apply(p).numpy())
    assert res.max() < 1e-9 and abs(est.s - T.s) < 1e-9 and torch.allclose(est.R, T.R, atol=1e-9)
