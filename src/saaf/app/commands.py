"""Commands that span the whole pipeline (fit, demo) register here."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def version() -> None:
        """Print the saaf version and the versions of the libraries it runs on."""
        import torch

        from saaf import __version__, threads

        typer.echo(f"saaf {__version__} (torch {torch.__version__})")
        typer.echo(threads.current().describe())

    @app.command()
    def fit(
        scene: Path = typer.Argument(..., help="Scene folder (SCENE_FORMAT layout)."),
        out: Path = typer.Option(
            ..., "--out", help="Run folder to write (created, or resumed if it exists)."
        ),
        preset: str = typer.Option(
            "offline",
            "--preset",
            help="offline: offline tracker and labeller, SIMULATED image encoder (needs ground truth); "
            "real: SAM2, VLM labeller, CLIP.",
        ),
        fast: bool = typer.Option(
            False, "--fast", help="Few steps and small resolution (tests, quick looks)."
        ),
    ) -> None:
        """Run every stage (splat, tracks, labels, features, autoencoder, field), skipping unchanged ones."""
        from saaf.app.fit import fit_and_print

        if preset == "offline":
            typer.echo("preset offline: the image encoder is SIMULATED from ground truth (not recognition)")
        fit_and_print(scene, out, preset, fast)

    @app.command()
    def demo(
        out: Path = typer.Option(
            Path("saaf-demo"), "--out", help="Folder for the scene, the run and the report."
        ),
        full: bool = typer.Option(
            False,
            "--full",
            help="Full-quality stage settings instead of the fast ones (far beyond 15 min on 2 CPUs).",
        ),
    ) -> None:
        """Synthesise the built-in scene, fit it with the offline preset (fast settings), run a scripted
        clarification dialogue and the evaluation; prints the transcript and where the report is."""
        from saaf.app.fit import demo as run_demo

        run_demo(out, fast=not full)
