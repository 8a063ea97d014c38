"""Full-image datamanager that also serves each image's 2D encoder features (cached on disk)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Type

import torch

from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.data.scene_box import SceneBox

from siren_ns.method.triangulate import TriangulationConfig


class SemanticSetupError(SystemExit):
    """A problem with the data or the encoder, found before training starts. Subclasses SystemExit so
    that ns-train ends with this one-line message instead of a traceback."""

    def __init__(self, message: str):
        super().__init__(f"semantic-splatfacto: {message}")


def _check_images(paths) -> None:
    from PIL import Image

    for path in paths:
        try:
            with Image.open(path) as im:
                im.verify()
        except FileNotFoundError:
            raise SemanticSetupError(f"{path}: image file does not exist") from None
        except Exception as e:  # noqa: BLE001 - PIL raises many kinds for broken files
            raise SemanticSetupError(f"{path}: unreadable image ({type(e).__name__}: {e})") from None


def _box_around(points: torch.Tensor, margin: float = 1.25) -> SceneBox:
    """A cube centred on the 2-98 % box of `points` ([P, 3]), its side that box's longest side times `margin`."""
    from siren_ns.gaussians import robust_box

    lo, hi = robust_box(points)
    c, half = (lo + hi) / 2, (hi - lo).max().clamp_min(1e-6) * margin / 2
    return SceneBox(aabb=torch.stack([c - half, c + half]).float())


def default_feature_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "siren_ns" / "features"


@dataclass
class SemanticDatamanagerConfig(FullImageDatamanagerConfig):
    """nerfstudio's full-image datamanager plus per-image semantic features."""

    _target: Type = field(default_factory=lambda: SemanticDatamanager)
    encoder: str = "openclip"
    """2D feature encoder: 'openclip' (CLIP ViT-B-16, text queries; weights from open_clip's cache or a
    download) or 'xfeat' (local descriptors, weights ship with the package, offline, no text)."""
    encoder_weights: Optional[Path] = None
    """Local weights file for encoders that need one (openclip); default: open_clip's cache."""
    feature_cache_dir: Path = field(default_factory=default_feature_cache)
    """Where per-image features are cached (keyed by image content and encoder settings)."""
    triangulate_points: bool = False
    """When the dataparser gives no seed points (no points3D_xyz, e.g. a capture without SfM points), seed
    the Gaussians with sparse coloured points triangulated from the training images and their known poses
    (SIFT, matches between pose-near pairs checked against the epipolar geometry, multi-view
    triangulation with reprojection and ray-angle filters). Eval images are never used. Cached on disk."""
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    """Settings of triangulate_points."""
    points_cache_dir: Optional[Path] = None
    """Where triangulated points are cached (keyed by the training images' pixels, their cameras and the
    settings); default: a 'points' folder inside feature_cache_dir."""
    semantic_targets: bool = True
    """Serve each image's encoder features, the semantic field's targets. False: images only, and no encoder is
    built or run (a map that carries baked features and trains no field, such as a fused map being finetuned)."""
    scene_box_from_points: bool = False
    """Replace the dataparser's scene box (a cube of side 2·scene_scale about the origin) by a cube around
    the seed points (their 2-98 % box, enlarged by 25 %): the semantic field's hash grid then covers the
    scene when poses are not centred and scaled (orientation, centring and auto-scale off)."""


class SemanticDatamanager(FullImageDatamanager):
    config: SemanticDatamanagerConfig

    def __init__(self, config: SemanticDatamanagerConfig, *args, test_mode: str = "val", **kwargs):
        data = config.data if config.data is not None else config.dataparser.data
        if data is None or not Path(data).exists():
            raise SemanticSetupError(f"{data}: dataset path does not exist")
        try:
            super().__init__(config, *args, test_mode=test_mode, **kwargs)
        except FileNotFoundError as e:  # raised deep inside the dataparser: name the file and what reads it
            raise SemanticSetupError(f"{data}: {e.filename or e} does not exist (the "
                                     f"{type(config.dataparser).__name__.removesuffix('Config')} needs it)") from None
        except json.JSONDecodeError as e:
            raise SemanticSetupError(f"{data}: a dataset file is not valid JSON ({e})") from None
        self.train_dataset.metadata["semantic_encoder"] = config.encoder
        if test_mode == "val":  # training: fail on bad images or missing weights now, not at step 0
            _check_images(self.train_dataparser_outputs.image_filenames)
            if config.semantic_targets:
                # The pipeline hands this metadata to the model, which sizes its field from it.
                self.train_dataset.metadata["semantic_dim"] = self.encoder.dim
                self.train_features  # noqa: B018 - computed (or read from the cache) before step 0
            meta = self.train_dataparser_outputs.metadata
            if config.triangulate_points and meta.get("points3D_xyz") is None:
                # The pipeline reads seed points from here after the datamanager is built.
                meta["points3D_xyz"], meta["points3D_rgb"] = self._triangulated_points()
            if config.scene_box_from_points and meta.get("points3D_xyz") is not None:
                self.train_dataset.scene_box = _box_around(meta["points3D_xyz"])  # what the model is given

    def _triangulated_points(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """Seed points from the training split only: ([P, 3] float32 in the dataparser's world frame,
        [P, 3] uint8 colours)."""
        import numpy as np

        from siren_ns.method.triangulate import cached_triangulation, load_views
        from siren_ns.render.cameras import OPENCV_TO_OPENGL

        tc = self.config.triangulation
        outputs = self.train_dataparser_outputs
        cams = outputs.cameras  # as parsed: the datamanager undistorts copies of them, not these
        data = Path(self.config.data)
        if not torch.all(cams.camera_type == CameraType.PERSPECTIVE.value):
            raise SemanticSetupError(f"{data}: triangulate_points supports perspective cameras only")
        files = [Path(f) for f in outputs.image_filenames]
        if tc.image_folder:
            root = data if data.is_dir() else data.parent
            files = [root / tc.image_folder / f.name for f in files]
        dist = None
        if cams.distortion_params is not None:
            d = cams.distortion_params.reshape(len(cams), -1).double().numpy()  # k1 k2 k3 k4 p1 p2
            if np.any(d[:, 3] != 0):
                raise SemanticSetupError(f"{data}: triangulate_points does not support the k4 distortion term")
            dist = np.stack([d[:, 0], d[:, 1], d[:, 4], d[:, 5], d[:, 2]], 1)  # OpenCV: k1 k2 p1 p2 k3
        c2w = torch.eye(4, dtype=torch.float64).repeat(len(cams), 1, 1)
        c2w[:, :3, :] = cams.camera_to_worlds.double()
        c2w = (c2w @ OPENCV_TO_OPENGL).numpy()  # the flip is its own inverse: OpenGL -> OpenCV axes
        sizes = list(zip(cams.width.reshape(-1).tolist(), cams.height.reshape(-1).tolist()))
        try:
            views = load_views(files, cams.get_intrinsics_matrices().double().numpy(), sizes, c2w, dist,
                               tc.max_image_side)
        except ValueError as e:
            raise SemanticSetupError(str(e)) from None
        cache = self.config.points_cache_dir or Path(self.config.feature_cache_dir) / "points"
        result = cached_triangulation(views, tc, cache)
        n = len(result.points)
        if n < tc.min_points:
            raise SemanticSetupError(
                f"{data}: only {n} points triangulated from the {len(files)} training images (at least "
                f"{tc.min_points} needed, --pipeline.datamanager.triangulation.min-points): too little texture or "
                "overlap between pose-near images, or wrong poses")
        from nerfstudio.utils.rich_utils import CONSOLE

        how = "read from the cache" if result.from_cache else f"in {result.seconds:.1f} s"
        CONSOLE.log(f"triangulate_points: {n} seed points from {len(files)} training images, "
                    f"{result.n_pairs} pairs, {how}")
        return torch.from_numpy(result.points).float(), torch.from_numpy(result.colors)

    @cached_property
    def encoder(self):
        """Built on first use: viewing or exporting a run needs no encoder (nor its weights)."""
        from siren_ns.semantics import EncoderWeightsMissing, get_encoder

        options = {} if self.config.encoder_weights is None else {"weights": str(self.config.encoder_weights)}
        try:
            return get_encoder(self.config.encoder, **options)
        except ValueError as e:
            raise SemanticSetupError(str(e)) from None
        except EncoderWeightsMissing as e:
            raise SemanticSetupError(f"{e}\n  Or train with --pipeline.datamanager.encoder xfeat") from None

    def _features(self, cached: List[Dict]) -> List[torch.Tensor]:
        from siren_ns.semantics.cache import FeatureCache

        images = [d["image"].float() / 255 if d["image"].dtype == torch.uint8 else d["image"] for d in cached]
        feats = [f.half() for f in FeatureCache(self.config.feature_cache_dir).get(images, self.encoder)]
        # Kept where the images are kept: on the GPU, a step then copies nothing from the host (a
        # copy from pageable memory waits for the GPU).
        if self.config.cache_images == "gpu":
            feats = [f.to(self.device) for f in feats]
        return feats

    @cached_property
    def train_features(self) -> List[torch.Tensor]:
        """Per training image, [h, w, D] float16 features of the (undistorted) cached image, on the
        datamanager's device when images are cached there (`cache_images` "gpu")."""
        return self._features(self.cached_train)

    @cached_property
    def eval_features(self) -> List[torch.Tensor]:
        return self._features(self.cached_eval)

    def next_train(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_train(step)
        if self.config.semantic_targets:
            data["semantic_features"] = self.train_features[data["image_idx"]]
        return camera, data

    def next_eval_image(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_eval_image(step)
        if self.config.semantic_targets:
            data["semantic_features"] = self.eval_features[data["image_idx"]]
        return camera, data
