"""``saaf label RUN``: text labels per tracked instance, at several ambiguity levels."""

from __future__ import annotations

import typer

from saaf.app.config_cli import Flat, RunArg, add_command, report_stage
from saaf.labels.stage import LabelConfig


def label(run: RunArg, /, force: bool = False, config: Flat[LabelConfig] = LabelConfig()) -> None:
    """Give every tracked instance labels from specific names to supercategories (labels/labels.json).

    The VLM's API key is read from $OPENAI_API_KEY only, so that it never enters run.json.

    Args:
        run: Run folder with tracks (from 'saaf track').
        force: Relabel even when inputs and config are unchanged.
        config: The label stage's settings.
    """
    from saaf.labels.stage import run_label
    from saaf.pipeline import Run

    res = run_label(Run.open(run), config, force=force)
    s = res.summary
    figures = (
        f"{s.get('instances')} instances, {s.get('labels_per_instance', 0):.0f} labels each on average, "
        f"{s.get('shared')} shared"
    )
    report_stage(res, f"labels [{s.get('backend')}]", figures, "from ground truth")


def register(app: typer.Typer) -> None:
    add_command(app, "label", label)
