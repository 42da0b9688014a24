"""``saaf features RUN``: image features per (track, frame) and text features per label."""

from __future__ import annotations

import typer

from saaf.app.config_cli import Flat, RunArg, add_command, report_stage
from saaf.features.stage import FeaturesConfig


def features(run: RunArg, /, force: bool = False, config: Flat[FeaturesConfig] = FeaturesConfig()) -> None:
    """Encode every tracked mask of the train views and every label text into one feature space.

    Args:
        run: Run folder with tracks and labels (from 'saaf track', 'saaf label').
        force: Recompute even when inputs and config are unchanged.
        config: The features stage's settings (--simulated KEY VALUE ...: settings of the simulated
            encoder, saaf.features.simulated.SimulatedSettings, e.g. --simulated noise 2.0).
    """
    from saaf.features.stage import run_features
    from saaf.pipeline import Run

    res = run_features(Run.open(run), config, force=force)
    s = res.summary
    figures = f"{s.get('num_image')} image, {s.get('num_text')} text, dim {s.get('dim')}"
    report_stage(res, f"features [{s.get('encoder')}]", figures, "image features from ground truth")


def register(app: typer.Typer) -> None:
    add_command(app, "features", features)
