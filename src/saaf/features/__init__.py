"""Image and text features in one space: CLIP (transformers) and the offline preset's simulated encoder."""

from saaf.features.base import Crop, Encoder
from saaf.features.stage import (
    FeaturesConfig,
    get_encoder,
    load_encoder_for,
    read_image_features,
    read_text_features,
    run_features,
)

__all__ = [
    "Crop",
    "Encoder",
    "FeaturesConfig",
    "get_encoder",
    "load_encoder_for",
    "read_image_features",
    "read_text_features",
    "run_features",
]
