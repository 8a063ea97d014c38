"""Full-image datamanager that also serves each image's 2D encoder features (cached on disk)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Type

import torch

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig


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


class SemanticDatamanager(FullImageDatamanager):
    config: SemanticDatamanagerConfig

    def __init__(self, config: SemanticDatamanagerConfig, *args, test_mode: str = "val", **kwargs):
        data = config.data if config.data is not None else config.dataparser.data
        if data is None or not Path(data).exists():
            raise SemanticSetupError(f"{data}: dataset path does not exist")
        super().__init__(config, *args, test_mode=test_mode, **kwargs)
        self.train_dataset.metadata["semantic_encoder"] = config.encoder
        if test_mode == "val":  # training: fail on bad images or missing weights now, not at step 0
            _check_images(self.train_dataparser_outputs.image_filenames)
            # The pipeline hands this metadata to the model, which sizes its field from it.
            self.train_dataset.metadata["semantic_dim"] = self.encoder.dim
            self.train_features  # noqa: B018 - computed (or read from the cache) before step 0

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
        data["semantic_features"] = self.train_features[data["image_idx"]]
        return camera, data

    def next_eval_image(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_eval_image(step)
        data["semantic_features"] = self.eval_features[data["image_idx"]]
        return camera, data
