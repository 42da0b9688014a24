"""``saaf label RUN``: text labels per tracked instance, at several ambiguity levels."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from saaf.label.stage import LabelConfig


def register(app: typer.Typer) -> None:
    d = LabelConfig()

    @app.command("label")
    def label(
        run: Path = typer.Argument(..., help="Run folder with tracks (from 'saaf track')."),
        backend: str = typer.Option(
            d.backend, help="'vlm' (OpenAI-compatible endpoint) or 'offline' (simulated from ground truth)."
        ),
        base_url: str = typer.Option(None, help="VLM endpoint URL; default $OPENAI_BASE_URL, else OpenAI."),
        model: str = typer.Option(None, help="VLM model name; default $SAAF_VLM_MODEL, else gpt-4o."),
        api_key: str = typer.Option(
            None, help="VLM API key; default $OPENAI_API_KEY (never written to the run folder)."
        ),
        num_frames: int = typer.Option(d.num_frames, help="Views in the VLM collage."),
        pool: int = typer.Option(
            d.pool, help="The collage's views are drawn among this many largest-area views."
        ),
        timeout: float = typer.Option(d.timeout, help="Seconds per VLM request."),
        retries: int = typer.Option(d.retries, help="VLM retries per instance, with exponential backoff."),
        json_mode: bool = typer.Option(
            d.json_mode, help="Ask the endpoint for JSON mode (off for servers without)."
        ),
        max_labels: int = typer.Option(d.max_labels, help="Labels per instance at most (offline backend)."),
        seed: int = typer.Option(d.seed, help="Seed of the collage's random choice of views."),
        test_every: int = typer.Option(d.test_every, help="Hold out every N-th view (0 = none)."),
        force: bool = typer.Option(False, help="Relabel even when inputs and config are unchanged."),
    ) -> None:
        """Give every tracked instance labels from specific names to supercategories (labels/labels.json)."""
        from saaf.label.stage import run_label
        from saaf.pipeline import Run

        if api_key:
            os.environ["OPENAI_API_KEY"] = api_key  # through the environment so it never enters run.json
        cfg = LabelConfig(
            backend=backend,
            max_labels=max_labels,
            base_url=base_url,
            model=model,
            num_frames=num_frames,
            pool=pool,
            timeout=timeout,
            retries=retries,
            json_mode=json_mode,
            seed=seed,
            test_every=test_every,
        )
        res = run_label(Run.open(run), cfg, force=force)
        s = res.summary
        tag = " (SIMULATED from ground truth)" if s.get("simulated") else ""
        state = "unchanged, skipped" if res.skipped else f"{res.seconds:.1f} s"
        typer.echo(
            f"labels [{s.get('backend')}]{tag}: {s.get('instances')} instances, "
            f"{s.get('labels_per_instance', 0):.0f} labels each on average, {s.get('shared')} shared "
            f"-> {res.dir} ({state})"
        )
