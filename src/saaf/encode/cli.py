"""``saaf features RUN``: image features per (track, frame) and text features per label."""

from __future__ import annotations

from pathlib import Path

import typer

from saaf.encode.stage import FeaturesConfig


def register(app: typer.Typer) -> None:
    d = FeaturesConfig()

    @app.command("features")
    def features(
        run: Path = typer.Argument(
            ..., help="Run folder with tracks and labels (from 'saaf track', 'saaf label')."
        ),
        encoder: str = typer.Option(
            d.encoder, help="'clip' (transformers CLIP) or 'simulated' (offline preset, reads ground truth)."
        ),
        model: str = typer.Option(d.model, help="CLIP hub id or local checkpoint folder (clip only)."),
        device: str = typer.Option(d.device, help="Torch device for CLIP, e.g. cpu or cuda."),
        dtype: str = typer.Option(d.dtype, help="CLIP weights dtype: float32, float16 or bfloat16."),
        batch_size: int = typer.Option(d.batch_size, help="Crops or texts per forward pass."),
        seed: int = typer.Option(d.seed, help="Seed of the simulated encoder."),
        min_area: int = typer.Option(d.min_area, help="Masks with fewer pixels get no image feature."),
        test_every: int = typer.Option(d.test_every, help="Hold out every N-th view (0 = none)."),
        sim: list[str] = typer.Option(
            [],
            help="Simulated-encoder option KEY=VALUE (repeatable), e.g. noise=2.0 or gap_weight=4.0; "
            "see saaf.encode.simulated.SimulatedEncoder.",
        ),
        force: bool = typer.Option(False, help="Recompute even when inputs and config are unchanged."),
    ) -> None:
        """Encode every tracked mask of the train views and every label text into one feature space."""
        from saaf.encode.stage import run_features
        from saaf.pipeline import Run

        cfg = FeaturesConfig(
            encoder=encoder,
            model=model,
            device=device,
            dtype=dtype,
            batch_size=batch_size,
            seed=seed,
            min_area=min_area,
            test_every=test_every,
            simulated=_sim_options(sim),
        )
        res = run_features(Run.open(run), cfg, force=force)
        tag = " (SIMULATED image features from ground truth)" if res.summary.get("simulated") else ""
        state = "unchanged, skipped" if res.skipped else f"{res.seconds:.1f} s"
        typer.echo(
            f"features [{res.summary.get('encoder')}]{tag}: {res.summary.get('num_image')} image, "
            f"{res.summary.get('num_text')} text, dim {res.summary.get('dim')} -> {res.dir} ({state})"
        )


def _sim_options(pairs: list[str]) -> dict[str, float]:
    """``["noise=2.0", ...]`` -> ``{"noise": 2.0}``, naming the bad item on error."""
    import inspect

    from saaf.encode.simulated import SimulatedEncoder
    from saaf.errors import SaafError

    known = set(inspect.signature(SimulatedEncoder).parameters) - {"scene", "seed", "text_cache"}
    out = {}
    for item in pairs:
        key, sep, value = item.partition("=")
        if not sep or key not in known:
            raise SaafError("--sim", f"'{item}' is not KEY=VALUE with KEY one of {', '.join(sorted(known))}")
        try:
            out[key] = float(value)
        except ValueError:
            raise SaafError("--sim", f"'{item}': {value!r} is not a number") from None
    return out
