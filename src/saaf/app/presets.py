"""Named sets of stage configs: ``offline`` (no model weights, simulated image encoder) and ``real``.

``fast`` shrinks every stage (few steps, small resolution) so that a whole fit of the small built-in
scene runs in about a minute on one CPU thread; the tests and the demo's quick mode use it.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

from saaf.errors import SaafError
from saaf.pipeline import STAGES

PRESETS = ("offline", "real")

# Stage name -> (module, config class, entry point ``run_<stage>(run, cfg) -> StageResult``). The configs'
# defaults are the stage owners' full-quality settings.
STAGE_API: dict[str, tuple[str, str, str]] = {
    "splat": ("saaf.splat", "SplatConfig", "run_splat"),
    "tracks": ("saaf.track", "TrackConfig", "run_track"),
    "labels": ("saaf.label", "LabelConfig", "run_label"),
    "features": ("saaf.encode", "FeaturesConfig", "run_features"),
    "autoencoder": ("saaf.space", "SpaceConfig", "run_autoencoder"),
    "field": ("saaf.field", "FieldConfig", "run_field"),
}

# Which backend each preset picks per stage.
_BACKENDS: dict[str, dict[str, dict[str, Any]]] = {
    "offline": {
        "tracks": {"backend": "offline"},
        "labels": {"backend": "offline"},
        "features": {"encoder": "simulated"},
    },
    "real": {
        "tracks": {"backend": "sam2"},
        "labels": {"backend": "vlm"},
        "features": {"encoder": "clip"},
    },
}

# Stage settings both presets change from the stage defaults (none at present: each stage's defaults are
# its owner's measured choice).
_COMMON: dict[str, dict[str, Any]] = {}

# What "fast" means per stage: few optimisation steps and fewer Gaussians.
_FAST: dict[str, dict[str, Any]] = {
    "splat": {"steps": 500, "init_points": 10_000, "max_gaussians": 20_000, "refine_start": 100},
    "field": {"steps": 150},
}


def stage_api(stage: str, which: str) -> Any:
    """The ``"config"`` class or the ``"runner"`` entry point of ``stage`` (imported on demand, so a
    missing stage names itself)."""
    if stage not in STAGE_API:
        raise SaafError(stage, f"unknown stage; stages are {', '.join(STAGES)}")
    module, config, runner = STAGE_API[stage]
    name = config if which == "config" else runner
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise SaafError(module, f"stage '{stage}' is not available ({e})") from None


def build_config(stage: str, **overrides: Any) -> Any:
    """``<Stage>Config(**overrides)``, with a clear error when an override names no field of it."""
    cls = stage_api(stage, "config")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise SaafError(f"{cls.__name__}", f"has no field(s) {', '.join(unknown)}")
    return cls(**overrides)


def preset_overrides(preset: str, fast: bool = False) -> dict[str, dict[str, Any]]:
    """Per-stage field overrides of a preset (plain dicts, no imports)."""
    if preset not in PRESETS:
        raise SaafError("--preset", f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    out: dict[str, dict[str, Any]] = {s: dict(_COMMON.get(s, {})) for s in STAGES}
    for stage, kw in _BACKENDS[preset].items():
        out[stage].update(kw)
    if fast:
        for stage, kw in _FAST.items():
            out[stage].update(kw)
    return out


def preset_configs(
    preset: str = "offline", fast: bool = False, stages: list[str] | tuple[str, ...] | None = None
) -> dict[str, Any]:
    """Stage name -> config instance for ``preset`` ("offline" | "real"); ``fast`` for tests and demos.

    ``stages`` limits the configs built (and the stage packages imported) to those named.
    """
    overrides = preset_overrides(preset, fast)
    return {s: build_config(s, **kw) for s, kw in overrides.items() if stages is None or s in stages}
