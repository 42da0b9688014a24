"""What the stages of a fit need, checked before the first one runs.

A real-preset fit spends minutes on the splat before it reaches the first model; a missing checkpoint,
a checkpoint of another architecture, a device this machine lacks, an API key not set or an endpoint
that does not answer must stop it at once, with one ``error:`` line each, not after the splat.
"""

from __future__ import annotations

from collections.abc import Mapping

from saaf.errors import SaafError


def check_prerequisites(configs: Mapping[str, object]) -> None:
    """Raise a SaafError for the first unmet prerequisite of the stages in ``configs``.

    ``configs``: stage name (``saaf.pipeline.STAGES``: splat, tracks, labels, features, ...) -> that
    stage's config (only the stages that will run: ``saaf.app.fit.stages_to_run``). Checked: every torch
    device named by a stage or a config nested in it exists; SAM2 (tracks, backend
    ``sam2``) and CLIP (features, encoder ``clip``) checkpoints resolve, have the right model_type and
    load with no more than a few missing or unexpected weights; the VLM (labels, backend ``vlm``) has its
    API key where the endpoint needs one and answers a one-token request.
    """
    from saaf.app.presets import device_fields
    from saaf.hub import check_device

    for stage, cfg in configs.items():
        for option, device in device_fields(cfg).items():
            check_device(device, f"{_field(stage)}.{option}")
    tracks = configs.get("tracks")
    if tracks is not None and getattr(tracks, "backend", None) == "sam2":
        from saaf.track.sam2 import load_sam2

        load_sam2(tracks.sam2)
    features = configs.get("features")
    if features is not None and getattr(features, "encoder", None) == "clip":
        from saaf.encode.stage import encoder_from_config

        encoder_from_config(features, scene=None)
    labels = configs.get("labels")
    if labels is not None and getattr(labels, "backend", None) == "vlm":
        _require("openai", "the VLM labeller")
        from saaf.label.vlm import VlmLabeller

        VlmLabeller(labels.vlm, seed=getattr(labels, "seed", 0)).probe()


def _field(stage: str) -> str:
    """The fit option prefix of a stage (``tracks`` -> ``track``), for error messages."""
    return {"tracks": "track", "labels": "label"}.get(stage, stage)


def _require(module: str, purpose: str) -> None:
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise SaafError(module, f"not installed; {purpose} needs it: pip install {module}")
