"""The SaaF feature space: metric-learning autoencoder, ambiguity scorers, calibration (docs/DESIGN.md §5)."""

from saaf.autoencoder.calibrate import Threshold, auroc, calibrate_threshold
from saaf.autoencoder.model import Autoencoder, ModelConfig
from saaf.autoencoder.scorers import AmbiguityScorer, make_scorer
from saaf.autoencoder.space import Prototypes, Space
from saaf.autoencoder.stage import run_autoencoder
from saaf.autoencoder.train import AutoencoderConfig

__all__ = [
    "AmbiguityScorer",
    "Autoencoder",
    "ModelConfig",
    "Prototypes",
    "Space",
    "AutoencoderConfig",
    "Threshold",
    "auroc",
    "calibrate_threshold",
    "make_scorer",
    "run_autoencoder",
]
