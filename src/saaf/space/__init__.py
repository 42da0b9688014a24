"""The SaaF feature space: metric-learning autoencoder, ambiguity scorers, calibration (docs/DESIGN.md §5)."""

from saaf.space.calibrate import Threshold, auroc, calibrate_threshold
from saaf.space.model import Autoencoder, ModelConfig
from saaf.space.scorers import AmbiguityScorer, make_scorer
from saaf.space.space import Prototypes, Space
from saaf.space.train import SpaceConfig, fit_space, run_autoencoder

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
