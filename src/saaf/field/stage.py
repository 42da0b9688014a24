"""The ``field`` stage: ``RUN/field/`` (language.pt, history.json), trained by ``saaf.field.train``."""

from __future__ import annotations

import dataclasses

from saaf.field.train import FieldConfig, train_field
from saaf.pipeline import Run, Stage, StageResult, stage_summary


def run_field(run: Run, cfg: FieldConfig | None = None, force: bool = False) -> StageResult:
    """Train the language field of ``run`` (stage ``cfg.out_name``, default ``RUN/field/language.pt``).

    It reads the space's codes, never its thresholds: a calibration change retrains no field."""
    cfg = cfg or FieldConfig()
    cfg.validate()
    upstream = [cfg.autoencoder if s == "autoencoder" else s for s in STAGE.upstream]
    for name in upstream:
        run.require(name)
    return run.run_stage(
        cfg.out_name,
        dataclasses.asdict(cfg),
        upstream,
        lambda out, work: train_field(run, cfg, out, work),
        force,
    )


def report(res: StageResult) -> str:
    return f"field: {res.dir} ({stage_summary(res)}); " + ", ".join(
        f"{k}={v}" for k, v in res.summary.items()
    )


STAGE = Stage(
    name="field",
    config=FieldConfig,
    runner=run_field,
    upstream=("splat", "tracks", "labels", "features", "autoencoder"),
    summary="Freeze the fitted Gaussians and learn a language feature per Gaussian.",
    report=report,
)
