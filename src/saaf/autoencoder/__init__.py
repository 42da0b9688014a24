"""The SaaF feature space: metric-learning autoencoder, ambiguity scorers, calibration (docs/DESIGN.md §5)."""

from saaf.autoencoder.calibrate import Threshold, auroc, calibrate_threshold
from saaf.autoencoder.model import Autoencoder, ModelConfig
from saaf.autoencoder.scorers import AmbiguityScorer, make_scorer
from saaf.autoencoder.space import Prototypes, Space
from saaf.autoencoder.train import SpaceConfig, fit_space, run_autoencoder

__all__ = [
    "AmbiguityScorer",
    "Autoencoder",
    "ModelConfig",
    "Prototypes",
    "Space",
    "SpaceConfig",
    "Threshold",
    "auroc",
    "calibrate_threshold",
    "fit_space",
    "make_scorer",
    "run_autoencoder",
]
