"""Commands that span the whole pipeline (fit, demo) register here."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import typer
import tyro

from saaf.app.presets import PipelineConfig, PresetName, offline, preset_config
from saaf.cli_kit import Flat, add_command
from saaf.errors import SaafError
from saaf.scene.cli import SceneArgs


def fit(
    scene: Flat[SceneArgs],
    out: Annotated[Path, tyro.conf.arg(aliases=("-o",))],
    preset: PresetName = "offline",
    fast: bool = False,
    config: Flat[PipelineConfig] = offline(),
) -> None:
    """Run every stage (splat, tracks, labels, features, autoencoder, calibration, field), skipping
    unchanged ones.

    Every stage setting is an option under the stage's name (--splat.steps 500 --tracks.min-frames 4);
    the defaults shown are those of the preset and --fast given on the same command line. run.json
    records the preset and --fast, and a stage command on the run (saaf field RUN) starts from them.

    Args:
        scene: The scene (docs/SCENE_FORMAT.md) and how the run reads it; recorded in RUN/run.json.
        out: Run folder to write (created, or resumed if it exists).
        preset: offline: offline tracker and labeller, SIMULATED image encoder (needs ground truth);
            real: SAM2, VLM labeller, CLIP.
        fast: Few optimisation steps and fewer Gaussians (tests, quick looks).
        config: Every stage's settings.
    """
    from saaf.app.fit import fit_and_print
    from saaf.features.stage import ENCODERS

    if ENCODERS[config.features.encoder].needs_ground_truth:  # a simulator of the offline preset
        typer.echo("the image encoder is SIMULATED from ground truth (offline preset; not recognition)")
    fit_and_print(scene.spec(), out, config, preset, fast)


def _preset_defaults(args: Sequence[str]) -> dict[str, Any]:
    """The config tree of the preset (and --fast) named in ``args``, as the defaults of the stage options.

    Read before parsing because the stage defaults depend on it; an unknown preset name keeps the
    offline tree, and tyro then rejects the name among the choices.
    """
    name, fast = "offline", False
    for k, a in enumerate(args):
        if a == "--preset" and k + 1 < len(args):
            name = args[k + 1]
        elif a.startswith("--preset="):
            name = a.split("=", 1)[1]
        elif a in ("--fast", "--no-fast"):
            fast = a == "--fast"
    try:
        return {"config": preset_config(name, fast)}
    except SaafError:
        return {"config": preset_config("offline", fast)}


def register(app: typer.Typer) -> None:
    @app.command()
    def version() -> None:
        """Print the saaf version and the versions of the libraries it runs on."""
        import torch

        from saaf import __version__, threads

        typer.echo(f"saaf {__version__} (torch {torch.__version__})")
        typer.echo(threads.current().describe())

    add_command(app, "fit", fit, defaults=_preset_defaults)

    @app.command()
    def demo(
        out: Path | None = typer.Option(
            None,
            "--out",
            help="Folder for the scene, the run and the report (default: $SAAF_CACHE/demo, "
            "demo-full with --full; $SAAF_CACHE is ~/.cache/saaf when unset).",
            show_default=False,
        ),
        full: bool = typer.Option(
            False,
            "--full",
            help="Full-quality stage settings instead of the fast ones: ~4 min of one CPU thread "
            "(237 CPU s; 13.5 min wall on a 2-core machine at load 3-10, 2026-12-22) against ~1.7 min "
            "(101 CPU s) for the fast demo.",
        ),
    ) -> None:
        """Synthesise the built-in scene, fit it with the offline preset (fast settings), run a scripted
        clarification dialogue and the evaluation; prints the transcript and where the report is."""
        from saaf.app.fit import demo as run_demo

        res = run_demo(out, fast=not full)
        typer.echo(f"look at it in a browser: saaf view {res['run']}")
