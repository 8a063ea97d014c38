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


def default_feature_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "siren_ns" / "features"


@dataclass
class SemanticDatamanagerConfig(FullImageDatamanagerConfig):
    """nerfstudio's full-image datamanager plus per-image semantic features."""

    _target: Type = field(default_factory=lambda: SemanticDatamanager)
    encoder: str = "xfeat"
    """2D feature encoder (see siren_ns.semantics.available_encoders()): 'openclip' needs CLIP weights;
    'xfeat' ships its weights and works offline."""
    encoder_weights: Optional[Path] = None
    """Local weights file for encoders that need one (openclip); default: open_clip's cache."""
    feature_cache_dir: Path = field(default_factory=default_feature_cache)
    """Where per-image features are cached (keyed by image content and encoder settings)."""


class SemanticDatamanager(FullImageDatamanager):
    config: SemanticDatamanagerConfig

    def __init__(self, config: SemanticDatamanagerConfig, *args, **kwargs):
        from siren_ns.semantics import get_encoder

        super().__init__(config, *args, **kwargs)
        options = {} if config.encoder_weights is None else {"weights": str(config.encoder_weights)}
        self.encoder = get_encoder(config.encoder, **options)
        # The pipeline hands this metadata to the model, which sizes its field from it.
        self.train_dataset.metadata["semantic_dim"] = self.encoder.dim
        self.train_dataset.metadata["semantic_encoder"] = self.encoder.name

    def _features(self, cached: List[Dict]) -> List[torch.Tensor]:
        from siren_ns.semantics.cache import FeatureCache

        images = [d["image"] for d in cached]
        return FeatureCache(self.config.feature_cache_dir).get(images, self.encoder)

    @cached_property
    def train_features(self) -> List[torch.Tensor]:
        """Per training image, [h, w, D] float16 features of the (undistorted) cached image."""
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
