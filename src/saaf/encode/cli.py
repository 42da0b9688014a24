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
        config: The features stage's settings (--simulated KEY VALUE ...: options of
            saaf.encode.simulated.SimulatedEncoder, e.g. --simulated noise 2.0).
    """
    from saaf.encode.stage import run_features
    from saaf.pipeline import Run

    _check_simulated_keys(config.simulated)
    res = run_features(Run.open(run), config, force=force)
    tag = " (SIMULATED image features from ground truth)" if res.summary.get("simulated") else ""
    typer.echo(
        f"features [{res.summary.get('encoder')}]{tag}: {res.summary.get('num_image')} image, "
        f"{res.summary.get('num_text')} text, dim {res.summary.get('dim')} -> {res.dir} "
        f"({stage_summary(res)})"
    )


def _check_simulated_keys(options: dict[str, float]) -> None:
    """Unknown simulated-encoder options name themselves (a typo would otherwise be silently ignored)."""
    import inspect

    from saaf.encode.simulated import SimulatedEncoder
    from saaf.errors import SaafError

    known = set(inspect.signature(SimulatedEncoder).parameters) - {"scene", "seed", "text_cache"}
    for key in options:
        if key not in known:
            raise SaafError("--simulated", f"unknown option {key!r}; options are {', '.join(sorted(known))}")


def register(app: typer.Typer) -> None:
    add_command(app, "features", features)
