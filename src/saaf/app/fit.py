"""``saaf fit``: every pipeline stage in order, each skipped when its inputs and config are unchanged."""

from __future__ import annotations

import importlib
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from saaf.app.presets import preset_configs
from saaf.errors import SaafError
from saaf.pipeline import STAGES, Run, StageResult

# Stage name -> (module, entry point ``run_<stage>(run, cfg) -> StageResult``).
RUNNERS: dict[str, tuple[str, str]] = {
    "splat": ("saaf.splat", "run_splat"),
    "tracks": ("saaf.track", "run_track"),
    "labels": ("saaf.label", "run_label"),
    "features": ("saaf.encode", "run_features"),
    "autoencoder": ("saaf.space", "run_autoencoder"),
    "field": ("saaf.field", "run_field"),
}


def runner(stage: str):
    """The ``run_<stage>`` entry point of a stage."""
    module, name = RUNNERS[stage]
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise SaafError(module, f"stage '{stage}' is not available ({e})") from None


def fit(
    scene_root: str | Path,
    out: str | Path,
    preset: str = "offline",
    fast: bool = False,
    only: Sequence[str] | None = None,
    configs: dict[str, Any] | None = None,
) -> list[StageResult]:
    """Run the pipeline's stages on ``scene_root`` into the run folder ``out``.

    ``only`` restricts the stages run (their upstream stages must already be in ``out``); ``configs``
    replaces the preset's config of any stage it names. Returns one StageResult per stage run, in order.
    """
    if only is not None:
        unknown = [s for s in only if s not in STAGES]
        if unknown:
            raise SaafError(
                "--only", f"unknown stage(s) {', '.join(unknown)}; stages are {', '.join(STAGES)}"
            )
    if not Path(scene_root).is_dir():
        raise SaafError(scene_root, "scene folder not found")
    cfgs = preset_configs(preset, fast)
    cfgs.update(configs or {})
    run = Run.create(out, scene_root)
    results = []
    for stage in STAGES:
        if only is not None and stage not in only:
            continue
        results.append(runner(stage)(run, cfgs[stage]))
    return results


def summary_table(results: Sequence[StageResult], wall_seconds: float | None = None):
    """A rich table of stage times and whether each stage was skipped."""
    from rich.table import Table

    table = Table(title="saaf fit")
    table.add_column("stage")
    table.add_column("status")
    table.add_column("seconds", justify="right")
    table.add_column("summary")
    for r in results:
        brief = ", ".join(f"{k}={_short(v)}" for k, v in list(r.summary.items())[:4])
        table.add_row(r.name, "skipped (unchanged)" if r.skipped else "ran", f"{r.seconds:.1f}", brief)
    if wall_seconds is not None:
        table.add_row("total", "", f"{wall_seconds:.1f}", "")
    return table


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    s = str(v)
    return s if len(s) <= 24 else s[:21] + "..."


def fit_and_print(scene_root: str | Path, out: str | Path, preset: str, fast: bool) -> list[StageResult]:
    """``fit`` with the summary table printed at the end (what ``saaf fit`` and ``saaf demo`` show)."""
    from rich.console import Console

    t0 = time.perf_counter()
    results = fit(scene_root, out, preset=preset, fast=fast)
    Console().print(summary_table(results, time.perf_counter() - t0))
    return results
