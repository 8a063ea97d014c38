"""Sparse 3D points triangulated from images whose cameras are known: seed points for splatfacto when a
capture has no SfM points.

Pipeline (`triangulate_views`), numpy except SIFT (OpenCV):

1. SIFT keypoints and descriptors per image; keypoints are undistorted into normalised camera
   coordinates (x, y) = K⁻¹[u, v, 1] with the camera's distortion removed.
2. Pairs: each image with its `neighbours` nearest cameras (centre distance) among those whose optical
   axes are within `max_pair_angle` of its own.
3. Matches per pair: mutual nearest neighbours (one matrix product of unit descriptors) that pass Lowe's
   ratio test both ways, then the epipolar constraint of the known relative pose (Sampson distance, pixels).
4. Tracks: connected components of the match graph over all keypoints.
5. Each track is triangulated by linear least squares over all its observations (DLT on normalised
   coordinates, in a frame centred and scaled by the cameras), refined by Gauss–Newton on the
   reprojection error; observations with a large reprojection error or behind the camera are dropped and
   a track keeps at most one observation per image; three rounds. A point is kept when it has at least
   `min_track_length` observations, all within `max_reprojection_error`, and its rays span at least
   `min_triangulation_angle`. Its colour is the mean image colour at its observations.

Pixel convention (nerfstudio's): pixel (i, j) covers [i, i+1] × [j, j+1], so its centre is (i+½, j+½).

`cached_triangulation` keys results on disk by image content, cameras and settings, so a second run
with the same training images and poses reads them back.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from siren_ns.io.atomic import atomic_path

CACHE_VERSION = 1
"""Bump when the algorithm changes what it returns for the same inputs (old cache entries are then ignored)."""


@dataclass
class TriangulationConfig:
    """Seed points triangulated from the training images with their known cameras."""

    image_folder: Optional[str] = None
    """Folder of the dataset (beside transforms.json) holding the same images at another resolution, e.g.
    'images' for the full-resolution photos when training on images_8; files are found by name.
    Default: the training images themselves. Intrinsics are scaled to the resolution found."""
    max_features: int = 8000
    """SIFT keypoints kept per image (the strongest)."""
    contrast_threshold: float = 0.02
    """SIFT contrast threshold (OpenCV's default is 0.04; lower finds more keypoints in low-texture images)."""
    neighbours: int = 8
    """Each image is matched with this many others: the nearest cameras by centre distance among those
    whose optical axes are within `max_pair_angle` of its own."""
    max_pair_angle: float = 60.0
    """Largest angle between two cameras' optical axes for them to be matched, degrees."""
    ratio: float = 0.8
    """Lowe's ratio test: best descriptor distance below this times the second best."""
    max_epipolar_error: float = 2.0
    """Largest Sampson distance of a match to the epipolar geometry of the known poses, pixels."""
    max_reprojection_error: float = 2.0
    """Largest reprojection error of a kept point in any of its observations, pixels."""
    min_triangulation_angle: float = 2.0
    """Smallest angle spanned by a kept point's rays, degrees (smaller: depth too uncertain)."""
    min_track_length: int = 2
    """Fewest images a kept point must be seen in."""
    max_points: int = 200_000
    """At most this many points are kept (a seeded random subset); 0 for no limit."""
    max_image_side: int = 1600
    """Images whose longer side exceeds this are shrunk to it (area filter) before SIFT; intrinsics follow."""
    min_points: int = 100
    """Fewer triangulated points than this is an error (the capture is too weak to seed a map)."""


@dataclass
class Views:
    """The images and cameras to triangulate from (numpy, CPU).

    images: N arrays [H, W, 3] uint8 RGB (sizes may differ); K: [N, 3, 3] intrinsics at each image's
    resolution, nerfstudio's pixel convention; dist: [N, 5] OpenCV distortion (k1, k2, p1, p2, k3) or
    None; c2w: [N, 4, 4] camera-to-world, OpenCV axes (x right, y down, z forward).
    """

    images: Sequence[np.ndarray]
    K: np.ndarray
    c2w: np.ndarray
    dist: Optional[np.ndarray] = None


@dataclass
class TriangulationResult:
    points: np.ndarray
    """[P, 3] float64, in the cameras' world frame."""
    colors: np.ndarray
    """[P, 3] uint8 RGB."""
    track_lengths: np.ndarray
    """[P] int: images each point is seen in."""
    n_images: int
    n_pairs: int
    """Image pairs matched."""
    n_matches: int
    """Matches that passed the ratio, mutual and epipolar tests, over all pairs."""
    n_tracks: int
    """Tracks (connected match components) before filtering."""
    seconds: float
    """Wall time of the computation (not of a cache read)."""
    from_cache: bool = False


# --- features ---------------------------------------------------------------------------------


def detect_sift(image: np.ndarray, config: TriangulationConfig) -> tuple[np.ndarray, np.ndarray]:
    """SIFT on one image. image: [H, W, 3] uint8 RGB -> (uv [K, 2] float64 in nerfstudio's pixel convention,
    descriptors [K, 128] float32)."""
    import cv2

    gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=config.max_features, contrastThreshold=config.contrast_threshold)
    kps, desc = sift.detectAndCompute(gray, None)
    if not kps:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    uv = np.array([kp.pt for kp in kps], dtype=np.float64) + 0.5  # OpenCV: pixel centres at integers
    return uv, desc.astype(np.float32)


def normalised_coordinates(uv: np.ndarray, K: np.ndarray, dist: Optional[np.ndarray]) -> np.ndarray:
    """uv: [M, 2] pixels (nerfstudio convention); K: [3, 3]; dist: [5] or None -> [M, 2] undistorted
    normalised camera coordinates."""
    if len(uv) == 0:
        return np.zeros((0, 2))
    if dist is None or not np.any(dist):
        return (uv - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    # OpenCV's radial-tangential model (k1, k2, p1, p2, k3), inverted by the fixed-point iteration OpenCV uses
    # (its undistortPointsIter is missing from some builds); it is shift-invariant in the principal point, so
    # the nerfstudio convention carries over.
    k1, k2, p1, p2, k3 = (list(np.asarray(dist, np.float64).ravel()) + [0.0] * 5)[:5]
    xd = (uv - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    x = xd.copy()
    for _ in range(50):
        u, v = x[:, 0], x[:, 1]
        r2 = u * u + v * v
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        du = 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
        dv = p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
        x_new = (xd - np.stack((du, dv), -1)) / radial[:, None]
        if np.abs(x_new - x).max() < 1e-12:
            return x_new
        x = x_new
    return x


# --- pairs and matches ------------------------------------------------------------------------


def pose_neighbour_pairs(c2w: np.ndarray, neighbours: int, max_angle_deg: float) -> np.ndarray:
    """c2w: [N, 4, 4] (OpenCV axes) -> [P, 2] int pairs (i < j): each image with its `neighbours` nearest
    cameras whose optical axes are within `max_angle_deg` of its own."""
    n = len(c2w)
    centres = c2w[:, :3, 3]
    axes = c2w[:, :3, 2]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    cos = np.clip(axes @ axes.T, -1.0, 1.0)
    dist[cos < np.cos(np.radians(max_angle_deg))] = np.inf
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for i in range(n):
        order = np.argsort(dist[i], kind="stable")[:neighbours]
        for j in order[np.isfinite(dist[i, order])]:
            pairs.add((min(i, j), max(i, j)))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def mutual_ratio_matches(desc1: np.ndarray, desc2: np.ndarray, ratio: float) -> np.ndarray:
    """desc1: [A, 128], desc2: [B, 128] -> [M, 2] index pairs: mutual nearest neighbours whose best
    distance is below `ratio` times the second best, in both directions. Distances are L2 between
    unit-normalised descriptors, from one matrix product (d² = 2 − 2 cos)."""
    if len(desc1) < 2 or len(desc2) < 2:
        return np.zeros((0, 2), np.int64)
    a = np.asarray(desc1, np.float32)
    b = np.asarray(desc2, np.float32)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    S = a @ b.T  # [A, B] cosines
    rows = np.arange(len(a))
    fwd = S.argmax(1)
    best = S[rows, fwd]
    S[rows, fwd] = -2.0
    second = S.max(1)
    S[rows, fwd] = best
    mutual = best >= S.max(0)[fwd]  # i is also the best of its column
    # the second best of a column whose best is a mutual row i: mask (i, fwd[i]) and take the max again
    S[rows[mutual], fwd[mutual]] = -2.0
    col_second = S.max(0)

    def dist(c):
        return np.sqrt(np.maximum(2.0 - 2.0 * c, 0.0))

    keep = mutual & (dist(best) < ratio * dist(second)) & (dist(best) < ratio * dist(col_second[fwd]))
    return np.stack([rows[keep], fwd[keep]], -1).astype(np.int64)


def world_to_camera(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """c2w: [N, 4, 4] -> (R [N, 3, 3], t [N, 3]) with x_cam = R x_world + t."""
    R = np.transpose(c2w[:, :3, :3], (0, 2, 1))
    t = -np.einsum("nij,nj->ni", R, c2w[:, :3, 3])
    return R, t


def sampson_distance(x1: np.ndarray, x2: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Sampson distance of normalised correspondences to the essential matrix E = [t]ₓ R of camera 2
    relative to camera 1 (x_2 = R x_1 + t). x1, x2: [M, 2] -> [M], in normalised units."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.einsum("mi,mi->m", h2, Ex1)
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-30))


# --- tracks and triangulation -----------------------------------------------------------------


def build_tracks(n_nodes: int, edges: np.ndarray) -> np.ndarray:
    """Connected components of a graph. edges: [E, 2] node ids -> [n_nodes] component id, -1 for
    nodes without an edge; components are numbered 0..C-1."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(edges) == 0:
        return np.full(n_nodes, -1, np.int64)
    g = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_nodes, n_nodes))
    _, labels = connected_components(g, directed=False)
    used = np.zeros(n_nodes, bool)
    used[edges.ravel()] = True
    labels = np.where(used, labels, -1)
    _, compact = np.unique(labels[used], return_inverse=True)
    out = np.full(n_nodes, -1, np.int64)
    out[used] = compact
    return out


def triangulate_dlt(track: np.ndarray, x: np.ndarray, R: np.ndarray, t: np.ndarray, n_tracks: int) -> np.ndarray:
    """Linear triangulation of every track from all its observations.

    track: [O] track id of each observation; x: [O, 2] normalised coordinates; R: [O, 3, 3], t: [O, 3]
    world-to-camera of each observation's camera -> [n_tracks, 4] homogeneous points (unit norm).
    Each observation adds the rows x·P₃ − P₁ and y·P₃ − P₂ of P = [R | t]; the point is the
    eigenvector of the smallest eigenvalue of the track's summed AᵀA.
    """
    P = np.concatenate([R, t[:, :, None]], 2)  # [O, 3, 4]
    r1 = x[:, 0:1] * P[:, 2] - P[:, 0]
    r2 = x[:, 1:2] * P[:, 2] - P[:, 1]
    AtA = np.einsum("oi,oj->oij", r1, r1) + np.einsum("oi,oj->oij", r2, r2)
    M = np.zeros((n_tracks, 4, 4))
    np.add.at(M, track, AtA)
    _, vecs = np.linalg.eigh(M)
    return vecs[:, :, 0]


def refine_points(X: np.ndarray, track: np.ndarray, x: np.ndarray, R: np.ndarray, t: np.ndarray,
                  iterations: int = 3) -> np.ndarray:
    """Gauss–Newton on the reprojection error in normalised coordinates, every track at once.

    X: [T, 3]; track, x, R, t as in `triangulate_dlt` -> [T, 3]. Observations behind their camera
    are left out of the step.
    """
    X = X.copy()
    T = len(X)
    for _ in range(iterations):
        Xc = np.einsum("oij,oj->oi", R, X[track]) + t
        z = Xc[:, 2]
        ok = z > 1e-9
        zs = np.where(ok, z, 1.0)
        proj = Xc[:, :2] / zs[:, None]
        r = np.where(ok[:, None], proj - x, 0.0)  # [O, 2]
        # d proj / d Xc = [[1/z, 0, -x/z²], [0, 1/z, -y/z²]]; d Xc / d X = R
        dproj = np.zeros((len(x), 2, 3))
        dproj[:, 0, 0] = 1 / zs
        dproj[:, 1, 1] = 1 / zs
        dproj[:, :, 2] = -proj / zs[:, None]
        J = np.einsum("oij,ojk->oik", dproj, R) * ok[:, None, None]  # [O, 2, 3]
        JtJ = np.zeros((T, 3, 3))
        Jtr = np.zeros((T, 3))
        np.add.at(JtJ, track, np.einsum("oji,ojk->oik", J, J))
        np.add.at(Jtr, track, np.einsum("oji,oj->oi", J, r))
        JtJ += 1e-9 * np.eye(3) * (np.trace(JtJ, axis1=1, axis2=2)[:, None, None] + 1e-12)
        X -= np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
    return X


def reprojection_errors(X: np.ndarray, track: np.ndarray, x: np.ndarray, R: np.ndarray, t: np.ndarray):
    """-> (errors [O] in normalised units, inf behind the camera; depth [O])."""
    Xc = np.einsum("oij,oj->oi", R, X[track]) + t
    z = Xc[:, 2]
    err = np.linalg.norm(Xc[:, :2] / np.where(z > 1e-9, z, 1.0)[:, None] - x, axis=-1)
    return np.where(z > 1e-9, err, np.inf), z


def max_ray_angles(X: np.ndarray, track: np.ndarray, centres: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Largest angle between any two rays of each track, degrees.

    X: [T, 3]; track: [O] (sorted or not); centres: [O, 3] the camera centre of each observation -> [T].
    """
    T = len(X)
    out = np.zeros(T)
    if len(track) == 0:
        return out
    order = np.argsort(track, kind="stable")
    tr = track[order]
    d = centres[order] - X[tr]
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-30)
    counts = np.bincount(tr, minlength=T)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(tr)) - starts[tr]
    for lo in range(0, T, chunk):
        hi = min(T, lo + chunk)
        sel = (tr >= lo) & (tr < hi)
        L = int(counts[lo:hi].max(initial=0))
        if L < 2:
            continue
        pad = np.zeros((hi - lo, L, 3))
        pad[tr[sel] - lo, slot[sel]] = d[sel]
        cos = np.einsum("tai,tbi->tab", pad, pad)
        valid = np.zeros((hi - lo, L), bool)
        valid[tr[sel] - lo, slot[sel]] = True
        cos = np.where(valid[:, :, None] & valid[:, None, :], cos, 1.0)
        out[lo:hi] = np.degrees(np.arccos(np.clip(cos.min((1, 2)), -1.0, 1.0)))
    return out


def _one_per_image(track: np.ndarray, image: np.ndarray, err: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Among active observations, keep for each (track, image) only the one with the smallest error."""
    idx = np.flatnonzero(active)
    order = idx[np.lexsort((err[idx], image[idx], track[idx]))]
    key_t, key_i = track[order], image[order]
    first = np.ones(len(order), bool)
    first[1:] = (key_t[1:] != key_t[:-1]) | (key_i[1:] != key_i[:-1])
    out = np.zeros_like(active)
    out[order[first]] = True
    return out


def _frame_normalisation(c2w: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and scale of the camera centres: triangulating in (X − centre) / scale keeps the linear
    system well conditioned whatever the world frame's translation and units."""
    centres = c2w[:, :3, 3]
    c = centres.mean(0)
    s = float(np.sqrt(((centres - c) ** 2).sum(-1).mean()))
    return c, (s if s > 1e-12 else 1.0)


def triangulate_views(views: Views, config: TriangulationConfig) -> TriangulationResult:
    """Sparse coloured points from images with known cameras (see the module docstring)."""
    t0 = time.perf_counter()
    n = len(views.images)
    K = np.asarray(views.K, np.float64)
    c2w = np.asarray(views.c2w, np.float64).copy()
    dist = None if views.dist is None else np.asarray(views.dist, np.float64)
    centre, scale = _frame_normalisation(c2w)
    c2w[:, :3, 3] = (c2w[:, :3, 3] - centre) / scale
    Rw, tw = world_to_camera(c2w)
    focal = 0.5 * (K[:, 0, 0] + K[:, 1, 1])  # pixels per normalised unit, per image

    uv, xs, descs = [], [], []
    for i, im in enumerate(views.images):
        u, d = detect_sift(im, config)
        uv.append(u)
        descs.append(d)
        xs.append(normalised_coordinates(u, K[i], None if dist is None else dist[i]))
    offsets = np.concatenate([[0], np.cumsum([len(u) for u in uv])])
    n_nodes = int(offsets[-1])

    pairs = pose_neighbour_pairs(c2w, config.neighbours, config.max_pair_angle)
    edges = []
    for i, j in pairs:
        m = mutual_ratio_matches(descs[i], descs[j], config.ratio)
        if len(m) == 0:
            continue
        R_rel = Rw[j] @ Rw[i].T
        t_rel = tw[j] - R_rel @ tw[i]
        err = sampson_distance(xs[i][m[:, 0]], xs[j][m[:, 1]], R_rel, t_rel) * 0.5 * (focal[i] + focal[j])
        m = m[err <= config.max_epipolar_error]
        edges.append(np.stack([m[:, 0] + offsets[i], m[:, 1] + offsets[j]], -1))
    edges = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)

    labels = build_tracks(n_nodes, edges)
    obs = np.flatnonzero(labels >= 0)
    n_tracks = int(labels.max(initial=-1)) + 1
    image_of = np.repeat(np.arange(n), np.diff(offsets))[obs]
    track = labels[obs]
    x = np.concatenate(xs)[obs] if n_nodes else np.zeros((0, 2))
    R, t = Rw[image_of], tw[image_of]
    thr = config.max_reprojection_error / focal[image_of]  # per observation, normalised units

    active = np.ones(len(obs), bool)
    X = np.zeros((n_tracks, 3))
    for _ in range(3):
        a = active
        H = triangulate_dlt(track[a], x[a], R[a], t[a], n_tracks)
        w = H[:, 3]
        finite = np.abs(w) > 1e-12
        X = H[:, :3] / np.where(finite, w, 1.0)[:, None]
        X = refine_points(X, track[a], x[a], R[a], t[a])
        err, _ = reprojection_errors(X, track, x, R, t)
        active = (err <= thr) & finite[track]
        active = _one_per_image(track, image_of, err, active)

    length = np.bincount(track[active], minlength=n_tracks)
    angle = max_ray_angles(X, track[active], c2w[image_of[active], :3, 3])
    keep = (length >= max(2, config.min_track_length)) & (angle >= config.min_triangulation_angle)
    keep &= np.isfinite(X).all(-1)

    # colours: mean over the kept observations of the image colour at the keypoint
    all_uv = np.concatenate(uv) if n_nodes else np.zeros((0, 2))
    rgb_sum = np.zeros((n_tracks, 3))
    for i in range(n):
        sel = active & (image_of == i)
        if not sel.any():
            continue
        im = views.images[i]
        p = np.floor(all_uv[obs[sel]]).astype(np.int64)
        p[:, 0] = np.clip(p[:, 0], 0, im.shape[1] - 1)
        p[:, 1] = np.clip(p[:, 1], 0, im.shape[0] - 1)
        np.add.at(rgb_sum, track[sel], im[p[:, 1], p[:, 0]].astype(np.float64))
    colors = rgb_sum / np.maximum(length, 1)[:, None]

    idx = np.flatnonzero(keep)
    if config.max_points and len(idx) > config.max_points:
        idx = np.sort(np.random.default_rng(0).choice(idx, config.max_points, replace=False))
    return TriangulationResult(
        points=X[idx] * scale + centre,
        colors=np.clip(np.round(colors[idx]), 0, 255).astype(np.uint8),
        track_lengths=length[idx],
        n_images=n, n_pairs=len(pairs), n_matches=len(edges), n_tracks=n_tracks,
        seconds=time.perf_counter() - t0,
    )


# --- reading images ---------------------------------------------------------------------------


def read_rgb8(path) -> np.ndarray:
    """Image file -> [H, W, 3] uint8 RGB (16-bit images scaled, alpha dropped); ValueError naming the file."""
    import cv2

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read the image ({e.strerror or e})") from None
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if arr is None:
        raise ValueError(f"{path}: not a readable image (empty, truncated or an unknown format)")
    if arr.dtype == np.uint16:
        arr = (arr / 257.0 + 0.5).astype(np.uint8)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    return np.ascontiguousarray(arr[..., 2::-1])  # BGR(A) -> RGB


def shrink(image: np.ndarray, K: np.ndarray, max_side: int) -> tuple[np.ndarray, np.ndarray]:
    """Shrink an image so its longer side is at most `max_side` (0: no limit), scaling K to match.
    image: [H, W, 3]; K: [3, 3] -> (image, K)."""
    H, W = image.shape[:2]
    if not max_side or max(H, W) <= max_side:
        return image, K
    import cv2

    f = max_side / max(H, W)
    w, h = max(1, round(W * f)), max(1, round(H * f))
    K = K.copy()
    K[0] *= w / W  # nerfstudio's convention: pixel edges at integers, so scaling is exact
    K[1] *= h / H
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA), K


def load_views(files: Sequence, K: np.ndarray, sizes: Sequence[tuple[int, int]], c2w: np.ndarray,
               dist: Optional[np.ndarray], max_side: int) -> Views:
    """Read the images of cameras whose intrinsics K ([N, 3, 3]) are given for image sizes `sizes` ((W, H)
    each); each file may hold the image at another resolution (e.g. the full-resolution photo of a
    downscaled training image), and K is scaled to what is read, then shrunk to `max_side`."""
    images, Ks = [], []
    for f, k, (W, H) in zip(files, np.asarray(K, np.float64), sizes):
        im = read_rgb8(f)
        k = k.copy()
        k[0] *= im.shape[1] / W
        k[1] *= im.shape[0] / H
        im, k = shrink(im, k, max_side)
        images.append(im)
        Ks.append(k)
    return Views(images=images, K=np.stack(Ks), c2w=np.asarray(c2w, np.float64), dist=dist)


# --- cache --------------------------------------------------------------------------------------


def triangulation_key(views: Views, config: TriangulationConfig) -> str:
    """SHA-256 of the images' pixels, the cameras and the settings."""
    h = hashlib.sha256()
    settings = {k: v for k, v in asdict(config).items() if k != "min_points"}  # a check, not a setting
    h.update(json.dumps({"version": CACHE_VERSION, "config": settings}, sort_keys=True).encode())
    for i, im in enumerate(views.images):
        im = np.ascontiguousarray(im)
        h.update(f"{im.dtype} {im.shape}".encode())
        h.update(im.tobytes())
        h.update(np.asarray(views.K[i], np.float64).tobytes())
        h.update(np.asarray(views.c2w[i], np.float64).tobytes())
        h.update(b"-" if views.dist is None else np.asarray(views.dist[i], np.float64).tobytes())
    return h.hexdigest()


def cached_triangulation(views: Views, config: TriangulationConfig, cache_dir) -> TriangulationResult:
    """`triangulate_views`, read from `cache_dir/<key>.npz` when the same images, cameras and settings were
    triangulated before; otherwise computed and stored there (atomically)."""
    path = Path(cache_dir) / f"{triangulation_key(views, config)[:32]}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                stats = json.loads(str(z["stats"]))
                return TriangulationResult(points=z["points"], colors=z["colors"], track_lengths=z["track_lengths"],
                                           from_cache=True, **stats)
        except (OSError, ValueError, KeyError, TypeError):
            pass  # damaged entry: recompute and replace it
    result = triangulate_views(views, config)
    stats = {k: getattr(result, k) for k in ("n_images", "n_pairs", "n_matches", "n_tracks", "seconds")}
    buf = io.BytesIO()
    np.savez(buf, points=result.points, colors=result.colors, track_lengths=result.track_lengths,
             stats=np.array(json.dumps(stats)))
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return result
