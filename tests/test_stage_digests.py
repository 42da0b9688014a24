"""A stage's digest covers the chosen backend's settings only (saaf.registry.Registry.digest_config)."""

from __future__ import annotations

import dataclasses

from saaf.features.stage import ENCODERS, FeaturesConfig
from saaf.labels.stage import LABELLERS, LabelsConfig
from saaf.pipeline import stage_digest
from saaf.tracks.config import TRACKERS, TracksConfig


def _digest(registry, cfg) -> str:
    return stage_digest(registry.digest_config(cfg), {"scene": "x"})


def test_another_backends_settings_do_not_rerun_a_stage_its_own_do(monkeypatch):
    track = TracksConfig(backend="offline")
    config = TRACKERS.digest_config(track)
    assert "sam2" not in config and "offline" in config and "offline_propagation" in config
    other_sam2 = dataclasses.replace(track, sam2=dataclasses.replace(track.sam2, model="elsewhere/sam2"))
    assert _digest(TRACKERS, other_sam2) == _digest(TRACKERS, track)
    finer = dataclasses.replace(
        track, offline=dataclasses.replace(track.offline, max_planes=track.offline.max_planes + 1)
    )
    assert _digest(TRACKERS, finer) != _digest(TRACKERS, track)
    # offline_propagation is read after any backend (reclaim_hidden): a SAM2 run's digest keeps it
    # (its weights hash left out: no weights here).
    monkeypatch.setitem(TRACKERS, "sam2", dataclasses.replace(TRACKERS["sam2"], digest=None))
    sam2 = TRACKERS.digest_config(dataclasses.replace(track, backend="sam2"))
    assert "offline" not in sam2 and "offline_propagation" in sam2 and "sam2" in sam2

    label = LabelsConfig(backend="offline")
    assert "vlm" not in LABELLERS.digest_config(label) and "max_labels" in LABELLERS.digest_config(label)
    other_vlm = dataclasses.replace(label, vlm=dataclasses.replace(label.vlm, model="another-model"))
    assert _digest(LABELLERS, other_vlm) == _digest(LABELLERS, label)
    vlm = dataclasses.replace(
        label, backend="vlm", vlm=dataclasses.replace(label.vlm, base_url="http://h:1/v1")
    )
    assert "vlm" in LABELLERS.digest_config(vlm) and "vlm_resolved" in LABELLERS.digest_config(vlm)
    assert _digest(
        LABELLERS, dataclasses.replace(vlm, vlm=dataclasses.replace(vlm.vlm, model="m2"))
    ) != _digest(LABELLERS, vlm)

    feats = FeaturesConfig(encoder="simulated")
    assert "clip" not in ENCODERS.digest_config(feats) and "simulated" in ENCODERS.digest_config(feats)
    other_clip = dataclasses.replace(feats, clip=dataclasses.replace(feats.clip, model="another/clip"))
    assert _digest(ENCODERS, other_clip) == _digest(ENCODERS, feats)
    noisier = dataclasses.replace(feats, simulated={"noise": 3.0})
    assert _digest(ENCODERS, noisier) != _digest(ENCODERS, feats)
