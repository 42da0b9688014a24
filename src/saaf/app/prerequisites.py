"""What the stages of a fit need, checked before the first one runs.

A real-preset fit spends minutes on the splat before it reaches the first model; a missing checkpoint,
a checkpoint of another architecture, a device this machine lacks, an API key not set or an endpoint
that does not answer must stop it at once, with one ``error:`` line each, not after the splat.

The checks are the backends' own: every registry entry (``saaf.registry.Backend``, the tracker's
``TrackerBackend``) may name a ``check`` function of the stage's config, so a new backend brings its
prerequisites in its one registration line and nothing here names a backend (docs/DESIGN.md §8).
"""

from __future__ import annotations

from collections.abc import Mapping

from saaf.app.stages import STAGES
from saaf.registry import Registry, check_backend, load_object

# Stage name -> the registry whose entry that stage's config selects (by the registry's option field:
# ``backend`` or ``encoder``): each stage's ``Stage.registry``. A stage without a choice of backend has none.
STAGE_REGISTRIES = {s.name: s.registry for s in STAGES if s.registry is not None}


def check_prerequisites(configs: Mapping[str, object]) -> None:
    """Raise a SaafError for the first unmet prerequisite of the stages in ``configs``.

    ``configs``: stage name (``saaf.app.stages.NAMES``: splat, tracks, labels, features, ...) -> that
    stage's config (only the stages that will run: ``saaf.app.fit.stages_to_run``). Checked: every torch
    device named by a stage or a config nested in it exists; then, stage by stage, the check of the
    backend the config selects (e.g. SAM2's and CLIP's checkpoints resolve, have the right model_type and
    load with no more than a few missing or unexpected weights; the VLM has its API key where the
    endpoint needs one and answers a one-token request).
    """
    from saaf.app.presets import device_fields
    from saaf.hub import check_device

    for stage, cfg in configs.items():
        for option, device in device_fields(cfg).items():
            check_device(device, f"--{stage}.{option.replace('_', '-')}")
    for stage, cfg in configs.items():
        if stage in STAGE_REGISTRIES:
            registry: Registry = load_object(STAGE_REGISTRIES[stage])
            check_backend(registry.selected(cfg), cfg)
