"""Prerequisite checks are the registries' hooks: a backend brings its own in its registration line."""

from __future__ import annotations

import pytest

from saaf.errors import SaafError

CALLS: list[str] = []


def failing_check(cfg) -> None:
    CALLS.append(cfg.encoder)
    raise SaafError("fake.weights", "not found: the fake encoder cannot run here")


def passing_check(cfg) -> None:
    CALLS.append(cfg.backend)


def test_a_registered_backend_brings_its_own_check(monkeypatch):
    from saaf.app.prerequisites import check_prerequisites
    from saaf.features.stage import ENCODERS, FeaturesConfig
    from saaf.registry import Backend

    CALLS.clear()
    monkeypatch.setitem(ENCODERS, "fake", Backend("nowhere:Nothing", check=f"{__name__}:failing_check"))
    cfg = FeaturesConfig(encoder="fake")
    with pytest.raises(SaafError, match="fake.weights: not found: the fake encoder cannot run here"):
        check_prerequisites({"features": cfg})
    assert CALLS == ["fake"]
    # Only the stages that will run are checked: a fit that skips the features stage does not call it.
    check_prerequisites({})
    assert CALLS == ["fake"]


def test_a_tracker_backend_check_gets_the_stage_config(monkeypatch):
    from saaf.app.prerequisites import check_prerequisites
    from saaf.tracks.config import TRACKERS, TrackerBackend, TracksConfig

    CALLS.clear()
    monkeypatch.setitem(
        TRACKERS, "fake", TrackerBackend("nowhere:nothing", check=f"{__name__}:passing_check")
    )
    check_prerequisites({"tracks": TracksConfig(backend="fake")})
    assert CALLS == ["fake"]


def test_the_offline_preset_has_nothing_to_check_and_the_real_one_names_its_checks():
    from saaf.app.prerequisites import STAGE_REGISTRIES, check_prerequisites
    from saaf.app.presets import offline, real
    from saaf.registry import load_object

    check_prerequisites(offline().by_stage())  # no weights, no endpoint: passes without loading a model
    checks = {
        stage: load_object(target).selected(cfg).check
        for stage, cfg in real().by_stage().items()
        for s, target in STAGE_REGISTRIES.items()
        if s == stage
    }
    assert checks == {
        "tracks": "saaf.tracks.sam2:check_sam2",
        "labels": "saaf.labels.vlm:check_vlm",
        "features": "saaf.features.stage:check_encoder",
    }
    for target in checks.values():
        assert callable(load_object(target))


def test_an_unknown_check_target_is_one_saaf_error(monkeypatch):
    from saaf.app.prerequisites import check_prerequisites
    from saaf.labels.stage import LABELLERS, LabelsConfig
    from saaf.registry import Backend

    monkeypatch.setitem(LABELLERS, "fake", Backend("nowhere:Nothing", check="saaf.nowhere:check"))
    with pytest.raises(SaafError, match="saaf.nowhere:check: cannot import"):
        check_prerequisites({"labels": LabelsConfig(backend="fake")})
