"""Commands that span the whole pipeline (fit, demo) register here."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def version() -> None:
        """Print the saaf version and the versions of the libraries it runs on."""
        import torch

        from saaf import __version__

        typer.echo(f"saaf {__version__} (torch {torch.__version__})")
