"""``saaf eval``: scores a fitted run and writes RUN/eval/metrics.json and RUN/eval/report.html."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer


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


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def eval_cmd(
        run: Path = typer.Argument(..., help="Run folder written by 'saaf fit'."),
        queries: Path = typer.Option(
            None,
            "--queries",
            help="Queries file in the SCENE_FORMAT layout, anywhere (default: the scene's).",
        ),
        views: str = typer.Option(
            "test", "--views", help="Which views to score: train, test (held out) or all."
        ),
        test_every: int = typer.Option(
            8, "--test-every", help="Every n-th view is held out (as in training)."
        ),
        as_json: bool = typer.Option(
            False, "--json", help="Print metrics.json instead of the summary table."
        ),
        ablation: bool = typer.Option(
            False, "--ablation", help="Also train and score the paper's ablation (best frame x label sets)."
        ),
        no_baselines: bool = typer.Option(
            False,
            "--no-baselines",
            help="Score SaaF only (skip the LangSplat-style and raw-feature baselines).",
        ),
    ) -> None:
        """Score SaaF and its baselines against ground truth: retrieval mIoU, ambiguity, clarification,
        3D boxes and query latency; writes RUN/eval/metrics.json and RUN/eval/report.html."""
        from saaf.eval.evaluate import EvalConfig, run_eval
        from saaf.io import read_json
        from saaf.pipeline import Run

        r = Run.open(run)
        cfg = EvalConfig(
            views=views,
            test_every=test_every,
            queries=str(queries) if queries else None,
            baselines=not no_baselines,
            ablation=ablation,
        )
        res = run_eval(r, cfg)
        metrics = read_json(res.dir / "metrics.json")
        if as_json:
            typer.echo(json.dumps(metrics, indent=2))
        else:
            print_summary(metrics, res.dir / "report.html")
