"""The calibration stage: every threshold the decision reads, chosen once on the training labels and
written to ``RUN/calibration/calibration.json`` (docs/DESIGN.md §5). A threshold-only change reruns this
stage alone: the autoencoder and the field above it read none of its settings."""

from saaf.calibration.stage import STAGE, CalibrationConfig, calibrate_space, fit_space, run_calibration

__all__ = ["STAGE", "CalibrationConfig", "calibrate_space", "fit_space", "run_calibration"]
