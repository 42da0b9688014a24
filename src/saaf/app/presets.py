"""Presets as typed config trees: one ``PipelineConfig`` holds every stage's config.

``offline`` picks the backends that need no model weights (the image encoder is simulated from ground
truth); ``real`` picks SAM2, the VLM labeller and CLIP. Every other setting is the stage owner's default.
``fast`` shrinks the optimisation stages so that a whole fit of the small built-in scene runs in about a
minute on one CPU thread; the tests and the demo's quick mode use it. ``saaf fit`` parses this tree, so any
preset value can be overridden on the command line (``--splat.steps 500 --track.min-frames 4``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Literal, get_args

from saaf.autoencoder.stage import run_autoencoder
from saaf.autoencoder.train import AutoencoderConfig
from saaf.calibration.stage import CalibrationConfig, run_calibration
from saaf.errors import SaafError
from saaf.features.stage import FeaturesConfig, run_features
from saaf.field.train import FieldConfig, run_field
from saaf.labels.stage import LabelConfig, run_label
from saaf.pipeline import STAGES, Run, StageResult
from saaf.splat.fit import SplatConfig, run_splat
from saaf.tracks.tracker import TrackConfig, run_track


@dataclass
class PipelineConfig:
    """Every stage's config, in pipeline order; a field is named as the command that runs the stage.

    Attributes:
        splat: ``saaf splat``: Gaussians fitted to the train views.
        track: ``saaf track``: instance tracks with stable ids.
        label: ``saaf label``: labels per track, specific to supercategory.
        features: ``saaf features``: image features per (track, frame), text features per label.
        autoencoder: ``saaf autoencoder``: the metric-learning space.
        calibration: ``saaf calibration``: the space's ambiguity thresholds and tau.
        field: ``saaf field``: a language feature per Gaussian.
        device: torch device of every stage that runs on one (the splat, SAM2, CLIP, the autoencoder and
            the field), e.g. cuda or cuda:1; it replaces each stage's own device option. Unset: each
            stage's own (cpu by default).
    """

    splat: SplatConfig = field(default_factory=SplatConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    field: FieldConfig = field(default_factory=FieldConfig)
    device: str | None = None

    def __post_init__(self) -> None:
        if self.device is None:
            return
        from saaf.hub import check_device

        check_device(self.device, "--device")  # before the stages' own checks, which name their option
        for name in FIELD_OF.values():
            setattr(self, name, with_device(getattr(self, name), self.device))

    def by_stage(self) -> dict[str, Any]:
        """Stage name (``STAGES``: splat, tracks, labels, ...) -> its config."""
        return {stage: getattr(self, name) for stage, name in FIELD_OF.items()}


def device_fields(cfg: Any, prefix: str = "") -> dict[str, str]:
    """Every ``device`` setting in a config and the configs nested in it, by option path
    (``{"sam2.device": "cpu"}`` for a TrackConfig)."""
    out: dict[str, str] = {}
    if not is_dataclass(cfg):
        return out
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if f.name == "device" and isinstance(value, str):
            out[prefix + f.name] = value
        elif is_dataclass(value):
            out.update(device_fields(value, f"{prefix}{f.name}."))
    return out


def with_device(cfg: Any, device: str) -> Any:
    """``cfg`` with every ``device`` setting in it and its nested configs set to ``device``: a stage that
    gains a device option is moved by ``saaf fit --device`` without a change here."""
    changes: dict[str, Any] = {}
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if f.name == "device" and isinstance(value, str):
            changes[f.name] = device
        elif is_dataclass(value) and device_fields(value):
            changes[f.name] = with_device(value, device)
    return replace(cfg, **changes) if changes else cfg


# Stage name in the run folder -> the PipelineConfig field (and command) that makes it.
FIELD_OF = {
    "splat": "splat",
    "tracks": "track",
    "labels": "label",
    "features": "features",
    "autoencoder": "autoencoder",
    "calibration": "calibration",
    "field": "field",
}
assert list(FIELD_OF) == STAGES and [f.name for f in fields(PipelineConfig)][:-1] == list(FIELD_OF.values())

# Stage name -> ``run_<stage>(run, cfg, force=False) -> StageResult``.
RUNNERS: dict[str, Callable[..., StageResult]] = {
    "splat": run_splat,
    "tracks": run_track,
    "labels": run_label,
    "features": run_features,
    "autoencoder": run_autoencoder,
    "calibration": run_calibration,
    "field": run_field,
}


def offline() -> PipelineConfig:
    """No model weights: geometric tracker, WordNet labeller, SIMULATED image encoder (needs ground truth)."""
    return PipelineConfig(
        track=TrackConfig(backend="offline"),
        label=LabelConfig(backend="offline"),
        features=FeaturesConfig(encoder="simulated"),
    )


def real() -> PipelineConfig:
    """The models: SAM2 tracker, VLM labeller (OpenAI-compatible endpoint), CLIP encoder."""
    return PipelineConfig(
        track=TrackConfig(backend="sam2"),
        label=LabelConfig(backend="vlm"),
        features=FeaturesConfig(encoder="clip"),
    )


PRESETS: dict[str, Callable[[], PipelineConfig]] = {"offline": offline, "real": real}
PresetName = Literal["offline", "real"]
assert set(get_args(PresetName)) == set(PRESETS)


def fast(cfg: PipelineConfig) -> PipelineConfig:
    """``cfg`` with few optimisation steps and fewer Gaussians (tests, the demo, quick looks)."""
    return replace(
        cfg,
        splat=replace(
            cfg.splat,
            steps=500,
            init_points=10_000,
            strategy=replace(cfg.splat.strategy, refine_start_iter=100, max_gaussians=20_000),
        ),
        # The splat's resolution, every pixel each step: building full-resolution rendering matrices
        # (~0.9 CPU s a view at 320x240) would cost more than 150 steps do.
        field=replace(cfg.field, steps=150, scale=None),
    )


def preset_config(name: str = "offline", fast_mode: bool = False) -> PipelineConfig:
    """The config tree of preset ``name`` ("offline" | "real"), shrunk by ``fast`` when ``fast_mode``."""
    if name not in PRESETS:
        raise SaafError("--preset", f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    cfg = PRESETS[name]()
    return fast(cfg) if fast_mode else cfg


def run_stage(stage: str, run: Run, cfg: Any, force: bool = False) -> StageResult:
    """Run pipeline stage ``stage`` (a name in ``STAGES``) of ``run`` with its config."""
    if stage not in RUNNERS:
        raise SaafError(stage, f"unknown stage; stages are {', '.join(STAGES)}")
    return RUNNERS[stage](run, cfg, force=force)
