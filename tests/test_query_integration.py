"""The issue's checks on the small run (built-in scene, offline preset, fast settings), held-out views:
specific queries retrieve their object (mean IoU >= 0.8, centroid within 3 cm), ambiguous ones are flagged
with their true ids among the candidates, and "apple" -> "the green one" ends on the green apple."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.pipeline import Run
from saaf.query import LanguageField
from saaf.query.checks import query_checks, scripted_dialogue
from saaf.track import TrackSet


@pytest.fixture(scope="module")
def field_and_checks(small_run):
    run = Run.open(small_run)
    lf = LanguageField.load(run)
    tracks = TrackSet.load(run.stage_dir("tracks"))
    views = lf.scene.split(8)[1]
    return lf, tracks, views, query_checks(lf, tracks, views)


def _object_ids(scene) -> set[int]:
    return {i.id for i in scene.objects}


def test_specific_queries_retrieve_their_object(field_and_checks):
    lf, _, _, checks = field_and_checks
    objects = _object_ids(lf.scene)
    rows = [r for r in checks["specific"] if set(r["ids"]) <= objects]
    assert len(rows) >= 7
    for r in rows:
        assert not r["flagged"], r
        assert r["target_gt"] == r["ids"][0], r
        assert r["views"] >= 1, r
        assert r["mean_iou"] >= 0.8, r


def test_specific_query_centroids_within_3cm(field_and_checks):
    lf, _, _, checks = field_and_checks
    objects = _object_ids(lf.scene)
    rows = [r for r in checks["specific"] if set(r["ids"]) <= objects]
    for r in rows:
        assert r.get("centroid_error_m", np.inf) <= 0.03, r


def test_ambiguous_queries_flagged_with_true_candidates(field_and_checks):
    _, _, _, checks = field_and_checks
    assert len(checks["ambiguous"]) >= 3
    for r in checks["ambiguous"]:
        assert r["flagged"], r
        assert r["recall"] == 1.0, r


def test_scripted_dialogue_ends_on_green_apple(field_and_checks):
    lf, tracks, views, _ = field_and_checks
    out = scripted_dialogue(lf, tracks, views[0])
    green = next(i.id for i in lf.scene.instances if i.label == "green apple")
    assert out["transcript"][0]["kind"] == "question"
    assert "apple" in out["transcript"][0]["saaf"]
    assert out["transcript"][1]["kind"] == "answer"
    assert out["final_gt"] == green


def test_mask_at_full_resolution_and_timings(field_and_checks):
    lf, _, views, _ = field_and_checks
    cam = lf.scene.frames[views[0]].camera
    res = lf.query("green apple", view=views[0])
    assert res.mask.shape == (cam.height, cam.width) and res.mask.dtype == bool
    assert res.mask.any()
    for part in ("encode", "compress", "score", "render", "locate"):
        assert res.timings[part] >= 0.0
    again = lf.query("green apple", view=views[0])
    assert again.timings["render"] < res.timings["render"] or res.timings["render"] < 1.0  # cached map
    np.testing.assert_array_equal(again.mask, res.mask)
    assert len(res.gaussians) > 0 and res.box.shape == (2, 3)
    assert np.all(res.box[0] <= res.centroid) and np.all(res.centroid <= res.box[1])
