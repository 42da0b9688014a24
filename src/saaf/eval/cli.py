"""``saaf eval``: scores a fitted run and writes RUN/eval/metrics.json and RUN/eval/report.html."""

from __future__ import annotations

import math
from json import dumps
from pathlib import Path

import typer

from saaf.cli_kit import Flat, RunArg, add_command
from saaf.eval.evaluate import EvalConfig


def print_summary(metrics: dict, report: Path | None = None) -> None:
    """A rich table of the headline figures per method."""
    from rich.console import Console
    from rich.table import Table

    def f(v) -> str:
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"

    t = Table(title=f"saaf eval ({metrics['views']} views: {len(metrics['view_indices'])})")
    for c in (
        "method",
        "mIoU",
        "mIoU objects",
        "mIoU closed",
        "AUROC",
        "amb. acc.",
        "clar. recall",
        "centroid err m",
    ):
        t.add_column(c, justify="left" if c == "method" else "right")
    for m, d in metrics["methods"].items():
        amb = d.get("ambiguity") or {}
        t.add_row(
            m, f(d["miou"]), f(d.get("miou_objects")), f(d["miou_closed"]), f(amb.get("auroc")),
            f(amb.get("accuracy")),
            f(d.get("clarification_recall")), f(d.get("centroid_error_m")),
        )  # fmt: skip
    con = Console()
    con.print(t)
    lat = metrics["latency_ms"]
    if "ratio_langsplat_over_saaf" in lat:
        con.print(
            f"latency per query: SaaF {lat['saaf']['total']:.1f} ms, LangSplat-style "
            f"{lat['langsplat']['total']:.1f} ms (ratio {lat['ratio_langsplat_over_saaf']:.2f}x)"
        )
    if metrics.get("simulated"):
        con.print("[yellow]the image encoder of this run is SIMULATED (offline preset): not recognition[/]")
    if report is not None:
        con.print(f"report: {report}")


def evaluate(run: RunArg, /, json: bool = False, config: Flat[EvalConfig] = EvalConfig()) -> None:
    """Score SaaF and its baselines against ground truth: retrieval mIoU, ambiguity, clarification,
    3D boxes and query latency; writes RUN/eval/metrics.json and RUN/eval/report.html.

    Args:
        run: Run folder written by 'saaf fit'.
        json: Print metrics.json instead of the summary table.
        config: The evaluation's settings.
    """
    from saaf.eval.evaluate import run_eval
    from saaf.io import read_json
    from saaf.pipeline import Run

    res = run_eval(Run.open(run), config)
    metrics = read_json(res.dir / "metrics.json")
    if json:
        typer.echo(dumps(metrics, indent=2))
    else:
        print_summary(metrics, res.dir / "report.html")


def register(app: typer.Typer) -> None:
    add_command(app, "eval", evaluate)
