"""The autoencoder stage: ``RUN/autoencoder/`` (model.pt, prototypes.npz, history.json), trained by
``saaf.autoencoder.train``; its thresholds are the calibration stage's (``saaf.calibration``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from saaf.autoencoder.space import TrainedModel
from saaf.autoencoder.train import (
    AutoencoderConfig,
    build_samples,
    compute_prototypes,
    load_inputs,
    train_model,
)
from saaf.pipeline import Run, Stage, StageResult, stage_summary


def run_autoencoder(run: Run, cfg: AutoencoderConfig | None = None, force: bool = False) -> StageResult:
    """Train the space into ``RUN/<cfg.out_name>/`` (model.pt, prototypes.npz, history.json); skipped when
    the features, labels and these settings are unchanged. Its thresholds are the calibration stage's."""
    cfg = (cfg or AutoencoderConfig()).resolved()
    config = cfg.to_dict()

    def train(out: Path, work: Path) -> dict[str, Any]:
        inputs = load_inputs(run)
        samples = build_samples(inputs, cfg)
        model, history = train_model(samples, cfg, work)
        TrainedModel(model, cfg.variant, compute_prototypes(model, samples), config).save(out, history)
        return {
            "variant": cfg.variant,
            "code_dim": int(model.config.code_dim),
            "epochs": cfg.epochs,
            "train_seconds": round(history["seconds"], 2),
            "simulated": inputs.simulated,
        }

    return run.run_stage(cfg.out_name, config, list(STAGE.upstream), train, force=force)


def report(res: StageResult) -> str:
    s = res.summary
    return (
        f"autoencoder: {s['variant']} d={s['code_dim']} {s['epochs']} epochs -> {res.dir} "
        f"({stage_summary(res)}); 'saaf calibration' sets its thresholds"
    )


STAGE = Stage(
    name="autoencoder",
    config=AutoencoderConfig,
    runner=run_autoencoder,
    upstream=("features", "labels"),
    summary="Train the metric-learning autoencoder: the space whose code norms tell ambiguous text.",
    report=report,
)
