"""``saaf track RUN``: instance tracking with stable ids across the train views."""

from __future__ import annotations

import typer

from saaf.app.config_cli import Flat, RunArg, add_command, stage_summary
from saaf.tracks.tracker import TrackConfig


def track(run: RunArg, /, force: bool = False, config: Flat[TrackConfig] = TrackConfig()) -> None:
    """Track instances over the train views; writes RUN/tracks/ (masks.npz, tracks.json).

    Args:
        run: Run folder made by 'saaf splat'.
        force: Re-run even when inputs and config are unchanged.
        config: The track stage's settings; each backend's own settings sit under its name.
    """
    from saaf.pipeline import Run
    from saaf.tracks.metrics import format_table
    from saaf.tracks.tracker import TrackSet, run_track

    res = run_track(Run.open(run), config, force=force)
    ts = TrackSet.load(res.dir)
    typer.echo(
        f"tracks: {len(ts.tracks)} tracks over {len(ts.frames)} frames, {len(ts.background_ids)} of them "
        f"background surfaces ({config.backend}; {stage_summary(res)})"
    )
    if ts.metrics is not None:
        typer.echo(format_table(ts.metrics))


def register(app: typer.Typer) -> None:
    add_command(app, "track", track)
