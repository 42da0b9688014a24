"""``saaf field RUN``: train the language field on the fitted splat."""

from __future__ import annotations

from pathlib import Path

import typer

from saaf.field.train import FieldConfig

# Option defaults come from the config dataclass so that each setting has one default.
_D = FieldConfig()


def register(app: typer.Typer) -> None:
    @app.command("field")
    def field_cmd(
        run: Path = typer.Argument(
            ..., help="Run folder with splat, tracks, features and autoencoder stages."
        ),
        targets: str = typer.Option(
            _D.targets, help="Pixel targets: 'best-frame' (the paper) or 'per-frame' (LangSplat-style)."
        ),
        steps: int = typer.Option(_D.steps, help="Optimisation steps (one training view per step)."),
        lr: float = typer.Option(_D.lr, help="Adam learning rate of the per-Gaussian features."),
        loss: str = typer.Option(_D.loss, help="Loss on supervised pixels: 'l1', 'cos' or 'l1+cos'."),
        scale: float = typer.Option(
            None, help="Render scale relative to the scene images (default: the splat's training scale)."
        ),
        autoencoder: str = typer.Option(_D.autoencoder, help="Run sub-folder of the feature space to use."),
        out_name: str = typer.Option(_D.out_name, help="Run sub-folder to write (e.g. a baseline's name)."),
        test_every: int = typer.Option(_D.test_every, help="Hold out every n-th view from training."),
        seed: int = typer.Option(_D.seed, help="Seed of the view order."),
        force: bool = typer.Option(False, help="Re-train even when inputs and config are unchanged."),
    ) -> None:
        """Freeze the fitted Gaussians and learn a language feature per Gaussian (writes RUN/field/)."""
        from saaf.field.train import run_field
        from saaf.pipeline import Run

        cfg = FieldConfig(
            targets=targets,
            steps=steps,
            lr=lr,
            loss=loss,
            scale=scale,
            autoencoder=autoencoder,
            out_name=out_name,
            test_every=test_every,
            seed=seed,
        )
        res = run_field(Run.open(run), cfg, force=force)
        state = "unchanged, skipped" if res.skipped else f"{res.seconds:.1f} s"
        typer.echo(f"field: {res.dir} ({state}); " + ", ".join(f"{k}={v}" for k, v in res.summary.items()))
