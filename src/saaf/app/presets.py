"""Presets as typed config trees: one ``PipelineConfig`` holds every stage's config.

``offline`` picks the backends that need no model weights (the image encoder is simulated from ground
truth); ``real`` picks SAM2, the VLM labeller and CLIP. Both grow the splat's Gaussian counts with the
training views' pixels (``SplatConfig.scale_to_pixels``). Every other setting is the stage owner's default.
``fast`` shrinks the optimisation stages so that a whole fit of the small built-in scene runs in about a
minute on one CPU thread (a capture with more views gets as many field steps per view, a larger one as
many Gaussians per pixel); the tests and the demo's quick mode use it. ``saaf fit`` parses this tree, so any
preset value can be overridden on the command line (``--splat.steps 500 --tracks.min-frames 4``); ``saaf
fit`` records the preset in run.json, and the stage commands start from the recorded one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal, get_args

from saaf.app.stages import NAMES, STAGES, stage
from saaf.errors import SaafError
from saaf.features.stage import FeaturesConfig
from saaf.labels.stage import LabelsConfig
from saaf.pipeline import Run, StageResult
from saaf.splat.fit import SplatConfig
from saaf.tracks.config import TracksConfig


def _post_init(self: Any) -> None:
    if self.device is None:
        return
    from saaf.hub import check_device

    check_device(self.device, "--device")  # before the stages' own checks, which name their option
    for name in NAMES:
        setattr(self, name, with_device(getattr(self, name), self.device))


def _by_stage(self: Any) -> dict[str, Any]:
    """Stage name (``saaf.app.stages.NAMES``: splat, tracks, labels, ...) -> its config."""
    return {name: getattr(self, name) for name in NAMES}


_DOC = (
    "Every stage's config, in pipeline order; a field is named as the stage (its package, folder and "
    "command).\n\nAttributes:\n"
    + "".join(f"    {s.name}: {s.summary} ({s.command})\n" for s in STAGES)
    + "    device: torch device of every stage that runs on one (the splat, SAM2, CLIP, the autoencoder and\n"
    "        the field), e.g. cuda or cuda:1; it replaces each stage's own device option. Unset: each\n"
    "        stage's own (cpu by default).\n"
)

# One field per stage (saaf.app.stages.STAGES), then the device every stage may share.
PipelineConfig = dataclasses.make_dataclass(
    "PipelineConfig",
    [(s.name, s.config, field(default_factory=s.config)) for s in STAGES] + [("device", str | None, None)],
    namespace={"__post_init__": _post_init, "by_stage": _by_stage, "__doc__": _DOC, "__module__": __name__},
)


def device_fields(cfg: Any, prefix: str = "") -> dict[str, str]:
    """Every ``device`` setting in a config and the configs nested in it, by option path
    (``{"sam2.device": "cpu"}`` for a TracksConfig)."""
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


def offline() -> PipelineConfig:
    """No model weights: geometric tracker, WordNet labeller, SIMULATED image encoder (needs ground truth)."""
    return PipelineConfig(
        splat=SplatConfig(scale_to_pixels=True),
        tracks=TracksConfig(backend="offline"),
        labels=LabelsConfig(backend="offline"),
        features=FeaturesConfig(encoder="simulated"),
    )


def real() -> PipelineConfig:
    """The models: SAM2 tracker, VLM labeller (OpenAI-compatible endpoint), CLIP encoder."""
    return PipelineConfig(
        splat=SplatConfig(scale_to_pixels=True),
        tracks=TracksConfig(backend="sam2"),
        labels=LabelsConfig(backend="vlm"),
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
        # 150 steps is 8 a training view of the built-in scene; a capture with more views gets as many.
        field=replace(cfg.field, steps=150, visits_per_view=8.0, scale=None),
    )


def preset_config(name: str = "offline", fast_mode: bool = False) -> PipelineConfig:
    """The config tree of preset ``name`` ("offline" | "real"), shrunk by ``fast`` when ``fast_mode``."""
    if name not in PRESETS:
        raise SaafError("--preset", f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    cfg = PRESETS[name]()
    return fast(cfg) if fast_mode else cfg


def run_stage(name: str, run: Run, cfg: Any, force: bool = False) -> StageResult:
    """Run pipeline stage ``name`` (one of ``saaf.app.stages.NAMES``) of ``run`` with its config."""
    return stage(name).runner(run, cfg, force=force)


def recorded_config(run_path: str | Path, name: str) -> Any:
    """The config stage ``name`` starts from in the run folder ``run_path``: that of the preset ``saaf
    fit`` recorded in its run.json (``--fast`` included), else the stage's default. A stage command on a
    fast run then trains the fast field, not the full one."""
    run = Run(run_path)
    recorded = run.preset if (run.path / "run.json").is_file() else None
    if not recorded or recorded.get("name") not in PRESETS:
        return stage(name).config()
    base = getattr(preset_config(recorded["name"], bool(recorded.get("fast"))), name)
    given = (recorded.get("config") or {}).get(name)
    return overlay(base, given) if isinstance(given, dict) else base


def overlay(cfg: Any, values: dict[str, Any]) -> Any:
    """``cfg`` (a config dataclass) with the settings in ``values`` (its ``dataclasses.asdict`` as run.json
    stored it) put back: nested configs field by field, JSON's lists as the tuples and strings as the paths
    the fields hold; a key the config no longer has is ignored (a run recorded by an older saaf)."""
    changes: dict[str, Any] = {}
    for f in fields(cfg):
        if not f.init or f.name not in values:
            continue
        cur, new = getattr(cfg, f.name), values[f.name]
        if is_dataclass(cur) and isinstance(new, dict):
            changes[f.name] = overlay(cur, new)
        elif isinstance(cur, tuple) and isinstance(new, list):
            changes[f.name] = tuple(new)
        elif isinstance(cur, Path) and isinstance(new, str):
            changes[f.name] = Path(new)
        else:
            changes[f.name] = new
    return replace(cfg, **changes)


def stage_defaults(name: str, run_option: str | None = None) -> Callable[[Sequence[str]], dict[str, Any]]:
    """The ``defaults`` of stage ``name``'s command (``saaf.cli_kit.add_command``): its config as the run
    named on the command line recorded it. The run is the first positional argument, or the value of
    ``run_option`` (``--out`` of ``saaf splat``)."""

    def defaults(args: Sequence[str]) -> dict[str, Any]:
        path = _run_argument(args, run_option)
        try:
            return {"config": recorded_config(path, name)} if path else {}
        except (SaafError, OSError, ValueError):  # an unreadable run.json is reported by the command itself
            return {}

    return defaults


def _run_argument(args: Sequence[str], option: str | None) -> str | None:
    """The run folder in a stage command's ``args``: the value of ``option`` (and its ``=`` form), or the
    first argument that is no option and names a run folder (an option's value is none)."""
    args = list(args)
    for k, a in enumerate(args):
        if option is not None:
            if a in (option, "-o") and k + 1 < len(args):
                return args[k + 1]
            if a.startswith(option + "="):
                return a.split("=", 1)[1]
        elif not a.startswith("-") and (Path(a) / "run.json").is_file():
            return a
    return None
