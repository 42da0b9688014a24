"""``RUN/calibration/``: the scorer, every scorer's ambiguity threshold and the retrieval threshold tau of
a trained space, calibrated on the training labels.

Calibration is its own stage so that changing a threshold setting recalibrates in seconds and retrains
nothing: its upstream is the trained space (and the features and labels it was trained on), and nothing
downstream (the field) reads it as an input.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.arrays import l2_normalise
from saaf.autoencoder.calibrate import CRITERIA, calibrate_threshold, calibration_stage
from saaf.autoencoder.scorers import SCORERS, make_scorer
from saaf.autoencoder.space import Space, TrainedModel
from saaf.autoencoder.train import (
    VARIANT_DEFAULTS,
    AutoencoderConfig,
    Inputs,
    build_samples,
    compute_prototypes,
    label_pairs,
    load_inputs,
    root_classes,
    train_model,
)
from saaf.calibration.absence import calibrate_run_absence
from saaf.calibration.decision import calibrate_labels
from saaf.errors import SaafError
from saaf.io import write_json
from saaf.pipeline import Run, Stage, StageResult, check_out_name, check_range, stage_line

PROTOTYPES = ("best_frame", "mean")


@dataclass
class CalibrationConfig:
    """Configuration of the calibration stage. ``None`` fields take the space's variant default or are
    calibrated."""

    scorer: str | None = None  # active ambiguity scorer: norm | gap | count | combined; None: the variant's
    criterion: str = "balanced_accuracy"  # threshold calibration criterion (or "accuracy")
    threshold: float | None = None  # hand-set ambiguity threshold on the active scorer's scale
    tau: float | None = None  # hand-set retrieval threshold (cosine)
    prototype: str = "best_frame"  # per-instance reference code: best_frame | mean
    autoencoder: str = "autoencoder"  # run sub-folder of the space to calibrate (autoencoder_<suffix>)

    def __post_init__(self) -> None:
        check_out_name(self.autoencoder, "autoencoder", "--autoencoder")
        check_range("--threshold", self.threshold)
        check_range("--tau", self.tau, -1, 1)
        if self.criterion not in CRITERIA:
            raise SaafError("--criterion", f"unknown criterion {self.criterion!r}; choose one of {CRITERIA}")
        if self.prototype not in PROTOTYPES:
            raise SaafError("--prototype", f"must be best_frame or mean, got {self.prototype!r}")
        if self.scorer is not None and self.scorer not in SCORERS:
            raise SaafError("--scorer", f"unknown scorer {self.scorer!r}; choose one of {', '.join(SCORERS)}")

    def resolved(self, variant: str) -> CalibrationConfig:
        """A copy with the scorer of the space's ``variant`` filled in; a scorer that reads code norms is
        refused for a variant whose codes have unit length (the norm carries no information)."""
        scorer = VARIANT_DEFAULTS[variant]["scorer"] if self.scorer is None else self.scorer
        if unit_codes(variant) and SCORERS[scorer].uses_norm:
            raise SaafError(
                "--scorer",
                f"{variant} codes have unit length: the norm scorer {scorer!r} carries no information",
            )
        return replace(self, scorer=scorer)

    def digest_config(self) -> dict[str, Any]:
        """What the stage's digest hashes: the settings, not the folder of the space (that is an
        upstream stage, whose digest counts)."""
        d = asdict(self)
        del d["autoencoder"]
        # What calibration.json holds changed (the decision's values, the absence cut): a run calibrated
        # before is recalibrated by its next fit (seconds) instead of refused at load.
        d["stores"] = CALIBRATION_CONTENTS
        return d

    @property
    def out_name(self) -> str:
        """The stage folder: ``calibration`` for ``autoencoder``, ``calibration_<suffix>`` for the rest."""
        return calibration_stage(self.autoencoder)


# Bumped when calibration.json gains or changes a value the query side reads.
CALIBRATION_CONTENTS = 2


def unit_codes(variant: str) -> bool:
    """Whether a variant's codes are normalised to unit length (the langsplat baseline's)."""
    return variant == "langsplat"


def calibrate_space(
    trained: TrainedModel,
    inputs: Inputs,
    cfg: CalibrationConfig,
    exclude_labels: tuple[str, ...] = (),
    encode: Any = None,
) -> dict[str, Any]:
    """Calibrate tau and every scorer's threshold on the training labels; returns calibration.json's dict.

    Ambiguity: every label text of labels.json (whatever label set trained the model, minus
    ``exclude_labels``), ambiguous when several tracks share it. Tau: cosine of each specific label's code
    to its own track's image codes (matches) vs other tracks' image codes.
    """
    cfg = cfg.resolved(trained.variant)
    model, prototypes = trained.model, trained.prototypes
    pairs = label_pairs(inputs.labels, "multiple", tuple(exclude_labels))
    texts = sorted({t for t, _, _ in pairs})
    if not texts:
        raise SaafError("labels/labels.json", "no labels to calibrate the ambiguity thresholds on")
    amb = {t: False for t in texts}
    owner: dict[str, int] = {}
    for t, tid, sh in pairs:
        amb[t] |= sh
        owner[t] = tid
    amb_arr = np.array([amb[t] for t in texts])
    with torch.no_grad():
        z = model.encode(torch.from_numpy(np.stack([inputs.text_index[t] for t in texts]).astype(np.float32)))
        z = z.numpy()
        img = inputs.image
        zi = model.encode(torch.from_numpy(np.asarray(img["feats"], np.float32))).numpy()
        ci = root_classes(img["track_ids"], inputs.labels)
    ref = prototypes.mean_codes if cfg.prototype == "mean" else prototypes.codes

    spec = [i for i, t in enumerate(texts) if not amb[t]]
    if spec:
        zs, zin = l2_normalise(z[spec], dtype=z.dtype), l2_normalise(zi, dtype=zi.dtype)
        cos = zs @ zin.T  # [S, K]
        own = np.array([owner[texts[i]] for i in spec])[:, None] == ci[None, :]
        tau_thr = calibrate_threshold(cos.ravel(), own.ravel(), cfg.criterion)
    else:
        tau_thr = None
    tau = {
        "threshold": cfg.tau if cfg.tau is not None else (tau_thr.threshold if tau_thr else 0.5),
        "criterion": "manual" if cfg.tau is not None else cfg.criterion,
        "auroc": tau_thr.auroc if tau_thr else float("nan"),
        "curve": tau_thr.curve if tau_thr else {},
    }

    # Each value once (issue 13): the active scorer's threshold lives in scorers[scorer].threshold (the
    # hand-set one when --threshold is given), read through Space.decide; no top-level copy, no mu.
    states = {}
    for name, cls in SCORERS.items():
        if unit_codes(trained.variant) and cls.uses_norm:
            continue
        s = make_scorer(name, ref, tau["threshold"])
        s.calibrate(z, amb_arr, cfg.criterion)
        if name == cfg.scorer and cfg.threshold is not None:
            s.set_threshold(cfg.threshold)
        states[name] = s.state()
    cal = {
        "scorer": cfg.scorer,
        "scorers": states,
        "tau": tau,
        "prototype": cfg.prototype,
        "criterion": cfg.criterion,
        "labels": {
            "texts": texts,
            "ambiguous": amb_arr.tolist(),
            "norms": np.linalg.norm(z, axis=1).tolist(),
        },
        "simulated": inputs.simulated,
    }
    # The query decision's own values (saaf.calibration.decision): stored, so that no field load calibrates.
    cal["decision"] = calibrate_labels(Space(trained, cal), inputs.labels, inputs.text_index, encode)
    # The absence cut of the query model (saaf.calibration.absence; None when nothing can be absent).
    cal["absence"] = calibrate_run_absence(Space(trained, cal), inputs.labels, inputs.text_index, encode)
    return cal


def fit_space(
    inputs: Inputs,
    cfg: AutoencoderConfig,
    calibration: CalibrationConfig | None = None,
    work_dir: Path | None = None,
    progress: bool | None = None,
) -> tuple[Space, dict[str, Any]]:
    """Samples -> trained model -> prototypes -> calibration, as a :class:`Space` plus its history (the
    autoencoder and calibration stages in memory, for benchmarks and tests)."""
    cfg = cfg.resolved()
    calibration = calibration or CalibrationConfig()
    samples = build_samples(inputs, cfg)
    model, history = train_model(samples, cfg, work_dir, progress)
    trained = TrainedModel(model, cfg.variant, compute_prototypes(model, samples), cfg.to_dict())
    return Space(trained, calibrate_space(trained, inputs, calibration, cfg.exclude_labels)), history


def run_calibration(run: Run, cfg: CalibrationConfig | None = None, force: bool = False) -> StageResult:
    """Calibrate the space ``RUN/<cfg.autoencoder>`` into ``RUN/<cfg.out_name>/calibration.json``;
    skipped when the space, its inputs and these settings are unchanged."""
    cfg = cfg or CalibrationConfig()
    space_dir = run.require(cfg.autoencoder)
    trained_config = run.manifest(cfg.autoencoder)["config"]
    resolved = cfg.resolved(trained_config.get("variant", "saaf"))

    def encoder() -> Any:  # only for a label text the features stage did not encode (an unlabelled track)
        from saaf.features import load_encoder_for

        return load_encoder_for(run)

    def calibrate(out: Path, work: Path) -> dict[str, Any]:
        trained = TrainedModel.load(space_dir)
        exclude = tuple(trained_config.get("exclude_labels", ()))
        cal = calibrate_space(
            trained, load_inputs(run), resolved, exclude, lambda t: encoder().encode_texts(t)
        )
        write_json(out / "calibration.json", cal)
        return {
            "scorer": cal["scorer"],
            "threshold": cal["scorers"][cal["scorer"]]["threshold"]["threshold"],
            "tau": cal["tau"]["threshold"],
            "simulated": cal["simulated"],
        }

    upstream = [cfg.autoencoder, *STAGE.upstream[1:]]
    return run.run_stage(cfg.out_name, resolved.digest_config(), upstream, calibrate, force=force)


def report(res: StageResult) -> str:
    s = res.summary
    figures = f"scorer {s['scorer']} threshold {s['threshold']:.4f} tau {s['tau']:.4f}"
    return stage_line(res, "calibration", figures, "features")


STAGE = Stage(
    name="calibration",
    config=CalibrationConfig,
    runner=run_calibration,
    upstream=("autoencoder", "features", "labels"),
    report=report,
    summary="Calibrate the space's ambiguity thresholds and its retrieval threshold tau on the labels.",
)
