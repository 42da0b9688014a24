"""``saaf features RUN``: image features per (track, frame) and text features per label."""

from __future__ import annotations

import typer

from saaf.app.config_cli import Flat, RunArg, add_command, stage_summary
from saaf.encode.stage import FeaturesConfig


def features(run: RunArg, /, force: bool = False, config: Flat[FeaturesConfig] = FeaturesConfig()) -> None:
    """Encode every tracked mask of the train views and every label text into one feature space.

    Args:
        run: Run folder with tracks and labels (from 'saaf track', 'saaf label').
        force: Recompute even when inputs and config are unchanged.
        config: The features stage's settings (--simulated KEY VALUE ...: settings of the simulated
            encoder, saaf.encode.simulated.SimulatedSettings, e.g. --simulated noise 2.0).
    """
    from saaf.encode.stage import run_features
    from saaf.pipeline import Run

    res = run_features(Run.open(run), config, force=force)
    tag = " (SIMULATED image features from ground truth)" if res.summary.get("simulated") else ""
    typer.echo(
        f"features [{res.summary.get('encoder')}]{tag}: {res.summary.get('num_image')} image, "
        f"{res.summary.get('num_text')} text, dim {res.summary.get('dim')} -> {res.dir} "
        f"({stage_summary(res)})"
    )


def register(app: typer.Typer) -> None:
    add_command(app, "features", features)
