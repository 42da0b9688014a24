"""``saaf track RUN``: instance tracking with stable ids across the train views."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from saaf.track.tracker import TrackConfig


def register(app: typer.Typer) -> None:
    @app.command("track")
    def track(
        run_dir: Path = typer.Argument(..., help="Run folder made by 'saaf splat'."),
        backend: str = typer.Option("offline", "--backend", help="offline (geometry, no weights) or sam2."),
        test_every: int = typer.Option(8, help="Hold out every N-th view (only train views are tracked)."),
        new_track_iou: float = typer.Option(0.3, help="A proposal below this IoU with every track is new."),
        min_frames: int = typer.Option(3, help="Drop tracks seen in fewer frames."),
        min_area: float = typer.Option(
            0.003, help="Drop tracks whose largest mask is below this image fraction."
        ),
        top_k: int = typer.Option(5, help="Largest-area frames listed per track (for labelling)."),
        sam2_model: str = typer.Option(
            "facebook/sam2.1-hiera-tiny", help="SAM2 hub id or local folder (transformers format)."
        ),
        sam2_points: int = typer.Option(16, help="SAM2 automatic masks: points per side of the grid."),
        device: str = typer.Option("cpu", help="Torch device for SAM2."),
        force: bool = typer.Option(False, help="Re-run even when inputs and config are unchanged."),
    ) -> None:
        """Track instances over the train views; writes RUN/tracks/ (masks.npz, tracks.json)."""
        from saaf.pipeline import Run
        from saaf.track.metrics import format_table
        from saaf.track.tracker import Sam2Config, TrackSet, run_track

        cfg = TrackConfig(
            backend=backend,
            test_every=test_every,
            new_track_iou=new_track_iou,
            min_frames=min_frames,
            min_area=min_area,
            top_k=top_k,
            sam2=replace(Sam2Config(), model=sam2_model, points_per_side=sam2_points, device=device),
        )
        run = Run.open(run_dir)
        res = run_track(run, cfg, force=force)
        ts = TrackSet.load(res.dir)
        state = "unchanged, skipped" if res.skipped else f"{res.seconds:.1f} s"
        typer.echo(f"tracks: {len(ts.tracks)} tracks over {len(ts.frames)} frames ({backend}; {state})")
        if ts.metrics is not None:
            typer.echo(format_table(ts.metrics))
