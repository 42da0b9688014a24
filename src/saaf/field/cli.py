"""``saaf field RUN``: train the language field on the fitted splat."""

from __future__ import annotations

import typer

from saaf.app.config_cli import Flat, RunArg, add_command, stage_summary
from saaf.field.train import FieldConfig


def field(run: RunArg, /, force: bool = False, config: Flat[FieldConfig] = FieldConfig()) -> None:
    """Freeze the fitted Gaussians and learn a language feature per Gaussian (writes RUN/field/).

    Args:
        run: Run folder with splat, tracks, features and autoencoder stages.
        force: Re-train even when inputs and config are unchanged.
        config: The field stage's settings.
    """
    from saaf.field.train import run_field
    from saaf.pipeline import Run

    res = run_field(Run.open(run), config, force=force)
    typer.echo(
        f"field: {res.dir} ({stage_summary(res)}); " + ", ".join(f"{k}={v}" for k, v in res.summary.items())
    )


def register(app: typer.Typer) -> None:
    add_command(app, "field", field)
