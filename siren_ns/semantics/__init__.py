"""2D image features for the semantic field: encoders (by name), an on-disk cache, relevancy."""

from siren_ns.semantics.cache import FeatureCache, ImageReadError, image_hash, read_image, sample_features, upsample
from siren_ns.semantics.encoders import (
    OFFLINE_ENCODERS,
    Encoder,
    EncoderWeightsMissing,
    OpenCLIPConfig,
    XFeatConfig,
    available_encoders,
    encoder_has_text,
    get_encoder,
    register_encoder,
)
from siren_ns.semantics.relevancy import CANONICAL_NEGATIVES, PCAColors, fit_pca_colors, pca_colors, relevancy, text_relevancy

__all__ = [
    "CANONICAL_NEGATIVES",
    "Encoder",
    "EncoderWeightsMissing",
    "FeatureCache",
    "ImageReadError",
    "OFFLINE_ENCODERS",
    "OpenCLIPConfig",
    "PCAColors",
    "XFeatConfig",
    "available_encoders",
    "encoder_has_text",
    "fit_pca_colors",
    "get_encoder",
    "image_hash",
    "pca_colors",
    "read_image",
    "register_encoder",
    "relevancy",
    "sample_features",
    "text_relevancy",
    "upsample",
]
