"""``saaf calibration RUN``: the thresholds of the trained space."""

from __future__ import annotations

import typer

from saaf.app.config_cli import Flat, RunArg, add_command, report_stage
from saaf.calibration.stage import CalibrationConfig


def calibration(
    run: RunArg, /, force: bool = False, config: Flat[CalibrationConfig] = CalibrationConfig()
) -> None:
    """Calibrate the space's ambiguity thresholds and tau on the training labels (RUN/calibration/).

    Args:
        run: Run folder with a trained autoencoder.
        force: Recalibrate even when inputs and config are unchanged.
        config: The calibration stage's settings.
    """
    from saaf.calibration.stage import run_calibration
    from saaf.pipeline import Run

    res = run_calibration(Run.open(run), config, force=force)
    s = res.summary
    figures = f"scorer {s['scorer']} threshold {s['threshold']:.4f} tau {s['tau']:.4f}"
    report_stage(res, "calibration", figures, "features")


def register(app: typer.Typer) -> None:
    add_command(app, "calibration", calibration)
